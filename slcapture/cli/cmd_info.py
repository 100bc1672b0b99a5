"""``slcapture info REC [--json] [--metadata-only]`` — what a recording holds.

Prints the device, camera, frame count, duration, emitter states, which
frames have reference planes or ground truth, and depth statistics (valid
fraction, min/median/max in metres, exact over all depth frames) as readable
text, or as one JSON object with ``--json``. A broken recording (missing or
truncated frame file, wrong size, bad ``recording.json``) is an error naming
the file, exit status 2.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from drivers.storage import Recording, load_recording

__all__ = ["register", "summarize_recording"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="describe a recording",
        description="Describe a recording directory: device, camera, frames, depth statistics.",
    )
    p.add_argument("recording", metavar="REC", help="recording directory (or its recording.json)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--metadata-only", action="store_true",
                   help="read recording.json only (no frame images, no depth statistics)")
    p.set_defaults(handler=run)


def _ranges(indices: list[int]) -> str:
    """``[0, 1, 2, 5]`` → ``"0-2, 5"``."""
    if not indices:
        return "none"
    parts, start, prev = [], indices[0], indices[0]
    for i in [*indices[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(parts)


def _truth_names(extra: dict) -> list[str]:
    truth = extra.get("sim_truth")
    if not isinstance(truth, list):
        return []
    return [f"{t.get('name', '?')}: {t.get('kind', '?')}" for t in truth if isinstance(t, dict)]


def summarize_recording(rec: Recording, read_frames: bool = True) -> dict:
    """A JSON-ready summary of a recording; ``read_frames`` loads every image (checks them too)."""
    frames = rec.frames
    cam = rec.camera
    emitter_on = [i for i, f in enumerate(frames) if f.emitter]
    summary: dict = {
        "path": str(rec.path),
        "format": rec.meta.format,
        "device": rec.device,
        "camera": cam.to_dict(),
        "depth_unit_m": rec.depth_unit_m,
        "n_frames": len(frames),
        "duration_s": rec.duration_s,
        "emitter": {"on": len(emitter_on), "off": len(frames) - len(emitter_on)},
        "frames_with_ir": sum(f.ir is not None for f in frames),
        "frames_with_depth": sum(f.depth is not None for f in frames),
        "reference_plane_frames": [
            i for i, f in enumerate(frames) if f.reference_plane is not None
        ],
        "truth_frames": [i for i, f in enumerate(frames) if "sim_truth" in f.extra],
        "truth_objects": sorted({n for f in frames for n in _truth_names(f.extra)}),
        "frames": [],
    }
    counts = np.zeros(65536, dtype=np.int64)
    n_pixels = 0
    for i, f in enumerate(frames):
        row: dict = {"index": f.index, "timestamp_s": f.timestamp_s, "emitter": f.emitter,
                     "ir": f.ir, "depth": f.depth}
        if f.reference_plane is not None:
            row["reference_plane"] = f.reference_plane.to_json()
        if read_frames:
            ir = rec.load_ir(i)
            if ir is not None:
                row["ir_mean"] = float(ir.mean())
            depth = rec.load_depth(i)
            if depth is not None:
                counts += np.bincount(depth.ravel(), minlength=65536)
                n_pixels += depth.size
                row["depth_valid_fraction"] = float(np.count_nonzero(depth)) / depth.size
        summary["frames"].append(row)
    if read_frames and n_pixels:
        valid = counts.copy()
        valid[0] = 0
        n_valid = int(valid.sum())
        stats: dict = {"valid_fraction": n_valid / n_pixels, "min_m": None, "median_m": None,
                       "max_m": None}
        if n_valid:
            nz = np.flatnonzero(valid)
            cum = np.cumsum(valid)
            # the lower median of the valid depth values (exact, from the histogram)
            median = int(np.searchsorted(cum, (n_valid + 1) // 2))
            unit = rec.depth_unit_m
            stats.update(min_m=float(nz[0]) * unit, median_m=median * unit,
                         max_m=float(nz[-1]) * unit)
        summary["depth"] = stats
    return summary


def _text(s: dict) -> str:
    cam = s["camera"]
    dev = s["device"]
    dist = cam["distortion"]
    lines = [
        f"recording   {s['path']}  ({s['format']})",
        f"device      {dev.get('vendor', '')} {dev.get('model', '')} serial "
        f"{dev.get('serial', '') or '-'}".rstrip(),
        f"camera      {cam['width']}x{cam['height']}  fx {cam['fx']:.2f} fy {cam['fy']:.2f} "
        f"cx {cam['cx']:.2f} cy {cam['cy']:.2f}  distortion {dist['model']}"
        + (f" {dist['coeffs']}" if dist["coeffs"] else ""),
        f"frames      {s['n_frames']} over {s['duration_s']:.3f} s  "
        f"(IR {s['frames_with_ir']}, depth {s['frames_with_depth']})",
        f"emitter     on {s['emitter']['on']}, off {s['emitter']['off']}",
        f"planes      reference plane in frames {_ranges(s['reference_plane_frames'])}",
        f"truth       ground truth in frames {_ranges(s['truth_frames'])}"
        + (f"  ({', '.join(s['truth_objects'])})" if s["truth_objects"] else ""),
        f"depth unit  {s['depth_unit_m']} m",
    ]
    d = s.get("depth")
    if d is not None:
        if d["median_m"] is None:
            lines.append(f"depth       valid {100 * d['valid_fraction']:.1f} %")
        else:
            lines.append(
                f"depth       valid {100 * d['valid_fraction']:.1f} %  min {d['min_m']:.3f} m  "
                f"median {d['median_m']:.3f} m  max {d['max_m']:.3f} m"
            )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    rec = load_recording(args.recording)
    summary = summarize_recording(rec, read_frames=not args.metadata_only)
    if args.json:
        print(json.dumps(summary))
    else:
        print(_text(summary))
    return 0

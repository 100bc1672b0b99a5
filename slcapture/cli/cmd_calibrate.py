"""``slcapture calibrate REC --out DIR`` — calibrate the projector and its dot pattern (paper §4).

Options: ``--frames SPEC`` (recording positions, e.g. ``1,3,5-11``; default
all), ``--checkerboard COLSxROWS --square-m S`` (take each shot's plane from
a checkerboard in the emitter-off frame just before its emitter-on frame,
instead of the frames' ``reference_plane``), ``--camera CAMERA.json|yaml`` (the
intrinsics of ``slcapture calibrate-camera``, or an OpenCV / ROS camera file, instead
of the recording's),
``--pattern-scale X``, ``--alternation N`` (eq. 5–6 iterations),
``--free center,rotation,focal``, ``--json`` (print the quality block to
stdout), ``--progress/--no-progress`` (a tqdm bar on stderr per stage and
iteration; default: when stderr is a terminal), ``--overwrite`` (replace a
calibration already in ``DIR``). Writes ``DIR/calibration.json`` and
``DIR/pattern.png`` staged and renamed into place on success
(``slcapture.cli._outputs``, ``drivers.storage.save_calibration``).

The helpers here (frame specs, camera files, gathering the shots of a
recording) are shared by ``calibrate-camera`` and ``sensitivity``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from core.calib_refine import FREE_PARAMETERS, CalibrationShot
from core.calibrate import CalibrationError, CalibrationOptions, calibrate, shot_mask
from core.camera import CameraModel
from core.formats import CALIBRATION_DEVICE_KEYS
from core.intrinsics import (
    Checkerboard,
    board_plane,
    board_pose,
    find_checkerboard,
    parse_checkerboard,
)
from core.primitives import Plane
from drivers.camera_files import CAMERA_FORMAT
from drivers.camera_files import load_camera_file as read_camera_file
from drivers.storage import (
    CALIBRATION_JSON,
    Recording,
    load_recording,
    save_calibration,
)
from slcapture.cli import CliError
from slcapture.cli._args import finite_cost, progress_enabled
from slcapture.cli._outputs import Outputs

__all__ = [
    "CAMERA_FORMAT",
    "ShotSource",
    "StageBar",
    "gather_shots",
    "load_camera_file",
    "parse_frame_spec",
    "register",
]

log = logging.getLogger(__name__)



def parse_frame_spec(spec: str | None, n_frames: int) -> list[int]:
    """``"1,3,5-9"`` → sorted recording positions; None or ``"all"`` = every frame."""
    if spec is None or spec.strip().lower() == "all":
        return list(range(n_frames))
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                if a < 0 or b >= n_frames:  # before the range is built: 0-99999999999
                    raise CliError(f"--frames: positions {a}-{b} outside the recording's "
                                   f"0-{n_frames - 1}")
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise CliError(f"--frames: expected positions like 1,3,5-9, got {part!r}") from None
    bad = sorted(i for i in out if not 0 <= i < n_frames)
    if bad:
        raise CliError(f"--frames: position(s) {bad} outside the recording's 0-{n_frames - 1}")
    return sorted(out)


def load_camera_file(path: str | Path) -> CameraModel:
    """The camera model of a ``calibrate-camera`` output (``slcapture.camera/1``), an
    OpenCV FileStorage or a ROS camera_info file (``drivers.camera_files``, told by content)."""
    return read_camera_file(path)


@dataclass(frozen=True)
class ShotSource:
    """Where a calibration shot came from: recording position of the dot frame, plane origin,
    (with a checkerboard) the board corners in the emitter-off frame, and the
    dot frame's depth in metres (NaN = invalid) if it has one."""

    position: int
    plane_from: str
    corners: np.ndarray | None = None
    off_position: int | None = None
    depth_m: np.ndarray | None = None


def gather_shots(
    rec: Recording,
    positions: list[int],
    camera: CameraModel,
    board: Checkerboard | None = None,
) -> tuple[list[CalibrationShot], list[ShotSource]]:
    """The calibration shots of a recording: emitter-on IR frames with a known plane.

    Without ``board``: each selected emitter-on frame with a ``reference_plane``.
    With ``board``: each selected emitter-on frame whose preceding frame is an
    emitter-off frame in which the checkerboard is found; the plane is the
    board's (``solvePnP`` with ``camera``). Masks from ``core.calibrate.shot_mask``.
    """
    shots: list[CalibrationShot] = []
    sources: list[ShotSource] = []
    selected = set(positions)
    for pos in positions:
        entry = rec.frames[pos]
        if not entry.emitter or entry.ir is None:
            continue
        corners = None
        off = None
        if board is not None:
            off = pos - 1
            if off < 0 or rec.frames[off].emitter or rec.frames[off].ir is None:
                log.warning("frame %d: no emitter-off frame before it; skipped", pos)
                continue
            if off not in selected and len(selected) < len(rec):
                log.debug("frame %d: using emitter-off frame %d for its checkerboard", pos, off)
            corners = find_checkerboard(rec.load_ir(off), board)
            if corners is None:
                log.warning(
                    "frame %d: no %dx%d checkerboard in frame %d; skipped",
                    pos,
                    board.cols,
                    board.rows,
                    off,
                )
                continue
            plane: Plane = board_plane(board_pose(corners, board, camera))
            origin = "checkerboard"
        elif entry.reference_plane is not None:
            plane = entry.reference_plane
            origin = "reference_plane"
        else:
            log.info("frame %d: no reference_plane; skipped", pos)
            continue
        frame = rec.load_frame(pos)
        depth_m = frame.depth_m() if frame.depth is not None else None
        mask = shot_mask(frame.ir, camera, plane, depth_m)
        if np.count_nonzero(mask) < 500:
            log.warning("frame %d: fewer than 500 pixels show the known plane; skipped", pos)
            continue
        shots.append(CalibrationShot(frame.ir, plane, mask, name=f"frame {pos}"))
        sources.append(ShotSource(pos, origin, corners, off, depth_m))
    return shots, sources


class StageBar:
    """``core.calibrate``'s progress callback as a tqdm bar per stage on stderr.

    ``enabled``: False for none, None for tqdm's choice (none when stderr is not a
    terminal); ``prefix`` goes before each stage's name; ``leave`` keeps finished bars."""

    def __init__(self, enabled: bool | None = True, prefix: str = "",
                 leave: bool = True) -> None:
        self.enabled = enabled
        self.prefix = prefix
        self.leave = leave
        self.stage: str | None = None
        self.bar: tqdm | None = None

    def __call__(self, stage: str, i: int, n: int, cost: float) -> None:
        if self.enabled is False:
            return
        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = tqdm(total=n, desc=self.prefix + stage, unit="it", file=sys.stderr,
                            leave=self.leave, disable=None if self.enabled is None else False)
        self.bar.n = min(i, n)
        self.bar.set_postfix(cost=finite_cost(cost))
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _square(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size in metres, got {text!r}") from None
    if not v > 0 or not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a positive size in metres, got {text}")
    return v


def _free(text: str) -> tuple[str, ...]:
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [p for p in parts if p not in FREE_PARAMETERS]
    if bad or not parts:
        raise argparse.ArgumentTypeError(
            f"expected a comma list of {', '.join(FREE_PARAMETERS)}, got {text!r}"
        )
    return parts


def add_board_arguments(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument(
        "--checkerboard",
        metavar="COLSxROWS",
        required=required,
        help="checkerboard inner corners, e.g. 8x6",
    )
    p.add_argument(
        "--square-m",
        type=_square,
        metavar="S",
        required=required,
        help="checkerboard square size in metres",
    )


def board_from_args(args: argparse.Namespace) -> Checkerboard | None:
    if args.checkerboard is None and args.square_m is None:
        return None
    if args.checkerboard is None or args.square_m is None:
        raise CliError("--checkerboard and --square-m go together")
    try:
        return parse_checkerboard(args.checkerboard, args.square_m)
    except ValueError as exc:
        raise CliError(f"--checkerboard: {exc}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the projector and its dot pattern from a recording",
        description="Calibrate the camera-projector pair and the unknown dot pattern (paper §4) "
        "from emitter-on IR frames of known planes; writes DIR/calibration.json "
        "and DIR/pattern.png.",
    )
    p.add_argument("recording", metavar="REC", help="calibration recording directory")
    p.add_argument("--out", required=True, metavar="DIR", help="directory to write")
    p.add_argument("--frames", metavar="SPEC", help="recording positions to use, e.g. 1,3,5-11")
    add_board_arguments(p, required=False)
    p.add_argument(
        "--camera", metavar="CAMERA.json|yaml",
        help="camera intrinsics: slcapture calibrate-camera's JSON, or an OpenCV FileStorage or "
             "ROS camera_info YAML (told by the content)",
    )
    p.add_argument(
        "--pattern-scale",
        type=_square,
        default=1.0,
        metavar="X",
        help="pattern resolution relative to the camera's (default 1)",
    )
    p.add_argument(
        "--alternation",
        type=int,
        default=CalibrationOptions.alternation_iterations,
        metavar="N",
        help="eq. 5-6 alternation iterations (default %(default)s)",
    )
    p.add_argument(
        "--free",
        type=_free,
        default=("center",),
        metavar="LIST",
        help="projector parameters the alternation refines (default center)",
    )
    p.add_argument(
        "--wall-quality",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="measure each wall's flatness deviation with the new calibration (default on)",
    )
    p.add_argument("--json", action="store_true", help="print the quality block to stdout")
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bars on stderr (default: when stderr is a terminal)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace a calibration already in DIR"
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    with Outputs(args.overwrite) as outputs:
        outputs.input_recording(args.recording, "REC")
        outputs.input_file(args.camera, "--camera")
        staged = outputs.calibration(args.out, "--out")
        code = _run(args, staged)
        outputs.commit()
    return code


def _run(args: argparse.Namespace, staged: Path) -> int:
    rec = load_recording(args.recording)
    camera = load_camera_file(args.camera) if args.camera else rec.camera
    if camera.shape != rec.camera.shape:
        raise CliError(
            f"--camera is {camera.width}x{camera.height} but the recording is "
            f"{rec.camera.width}x{rec.camera.height}"
        )
    board = board_from_args(args)
    positions = parse_frame_spec(args.frames, len(rec))
    shots, sources = gather_shots(rec, positions, camera, board)
    if len(shots) < 2:
        where = "a checkerboard" if board is not None else "a reference_plane"
        raise CliError(
            f"{args.recording}: {len(shots)} usable calibration shot(s) (emitter-on frames with "
            f"{where}); at least 2 planes at different distances are needed"
        )
    if args.alternation < 0:
        raise CliError(f"--alternation must be >= 0, got {args.alternation}")
    options = CalibrationOptions(
        pattern_scale=args.pattern_scale, alternation_iterations=args.alternation, free=args.free
    )
    bar = StageBar(progress_enabled(args.progress))
    try:
        depths = [s.depth_m for s in sources] if args.wall_quality else None
        cal = calibrate(camera, shots, options, progress=bar, depths_m=depths)
    except CalibrationError as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    quality = dict(cal.quality)
    quality["recording"] = str(Path(args.recording))
    quality["frames"] = [s.position for s in sources]
    quality["plane_source"] = sorted({s.plane_from for s in sources})
    if args.camera:
        quality["camera_file"] = str(args.camera)
    # the calibration belongs to the camera of the recording it was solved from
    device = {k: str(rec.device.get(k, "")) for k in CALIBRATION_DEVICE_KEYS}
    cal = replace(cal, quality=quality, device=device)
    save_calibration(cal, staged)
    path = Path(args.out) / CALIBRATION_JSON
    if args.json:
        print(json.dumps({"path": str(path), "quality": quality}))
    else:
        c = quality["projector_center_m"]
        print(
            f"calibration: {path}\n"
            f"  shots used      {quality['images_used']}\n"
            f"  projector centre [{c[0] * 1e3:.2f}, {c[1] * 1e3:.2f}, {c[2] * 1e3:.2f}] mm "
            f"(baseline {quality['baseline_m'] * 1e3:.2f} mm)\n"
            f"  cost per image  mean {quality['cost_mean']:.4f}, "
            f"max {max(quality['cost_per_image']):.4f}\n"
            f"  pattern         {cal.projector.width}x{cal.projector.height}, "
            f"coverage {100 * quality['pattern_coverage']:.1f} %"
        )
        if "fd_refined_mean_fd_mm" in quality:
            print(
                "  walls           flatness deviation of the depth (extremes / 99th pct): "
                f"{quality['fd_least_squares_mean_fd_mm']:.2f} / "
                f"{quality['fd_least_squares_mean_fd_p99_mm']:.2f} mm against the least-squares "
                f"plane, {quality['fd_refined_mean_fd_mm']:.2f} / "
                f"{quality['fd_refined_mean_fd_p99_mm']:.2f} mm against the refined plane"
            )
    return 0

"""``slcapture sensitivity CAL REC`` — how pixel noise in the calibration inputs spreads.

Options: ``--noise 0.05,0.1,0.5,1.0`` (σ in pixels of the checkerboard
corners), ``--trials N`` (re-calibrations per level, default 3),
``--checkerboard COLSxROWS --square-m S`` (perturb the corners detected in
the emitter-off frames; without it, the corners of a virtual 8×6 board of
5 cm squares on each known plane), ``--frames SPEC``, ``--eval N``
(evaluation shots, default 4), ``--plot PNG`` (default ``sensitivity.png``
beside CAL), ``--seed S``, ``--json``. Prints a table per noise level —
the spread of the projector centre (the second seed's Table 2) and the
resulting plane errors and flatness deviation (its Figure 5) — and draws
the plot with OpenCV (three panels: centre shift, plane errors, FD). An
existing plot needs ``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from core.intrinsics import Checkerboard
from core.quality import sensitivity_analysis, summarize_sensitivity
from drivers.storage import atomic_write_bytes, load_calibration, load_recording
from slcapture.cli import CliError
from slcapture.cli._args import positive_int, progress_enabled
from slcapture.cli._outputs import Outputs
from slcapture.cli.cmd_calibrate import (
    StageBar,
    add_board_arguments,
    board_from_args,
    gather_shots,
    parse_frame_spec,
)

__all__ = ["plot_sensitivity", "register"]

VIRTUAL_BOARD = Checkerboard(8, 6, 0.05)


def _levels(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected pixel levels like 0.05,0.1,0.5, got {text!r}"
        ) from None
    if not vals or any(not np.isfinite(v) or v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"noise levels must be positive pixels, got {text!r}")
    return vals




def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensitivity",
        help="spread of a calibration under pixel noise in its inputs",
        description="Perturb the checkerboard corners behind a calibration's planes with pixel "
        "noise, re-calibrate, and tabulate the spread of the projector centre, the "
        "resulting plane errors and the flatness deviation; writes a PNG plot.",
    )
    p.add_argument("calibration", metavar="CAL", help="calibration.json (or its directory)")
    p.add_argument("recording", metavar="REC", help="the calibration recording")
    p.add_argument(
        "--noise",
        type=_levels,
        default=[0.05, 0.1, 0.5, 1.0],
        metavar="LIST",
        help="corner noise levels, pixels (default 0.05,0.1,0.5,1.0)",
    )
    p.add_argument(
        "--trials",
        type=positive_int,
        default=3,
        metavar="N",
        help="re-calibrations per level (default 3)",
    )
    add_board_arguments(p, required=False)
    p.add_argument("--frames", metavar="SPEC", help="recording positions to use")
    p.add_argument(
        "--eval", type=positive_int, default=4, metavar="N", help="evaluation shots (default 4)"
    )
    p.add_argument("--plot", metavar="PNG", help="plot file (default sensitivity.png beside CAL)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--json", action="store_true", help="print the table as JSON to stdout")
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr (default: when stderr is a terminal)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing plot")
    p.set_defaults(handler=run)


def plot_sensitivity(summary: list[dict]) -> np.ndarray:
    """Three panels (BGR uint8, 1200×400) against the noise level: the projector centre's RMS
    shift, the refined planes' errors, and the flatness deviation."""
    w, h, pad = 400, 400, 60
    img = np.full((h, 3 * w, 3), 255, np.uint8)
    levels = [s["noise_px"] for s in summary]
    xs = [pad + i * (w - 1.5 * pad) / max(1, len(levels) - 1) for i in range(len(levels))]
    blue, green, red = (200, 60, 20), (40, 160, 40), (30, 30, 200)
    panels = [
        (
            "projector centre RMS shift [mm]",
            [
                ("x", [s["center_rms_shift_mm"][0] for s in summary], blue),
                ("y", [s["center_rms_shift_mm"][1] for s in summary], green),
                ("z", [s["center_rms_shift_mm"][2] for s in summary], red),
            ],
        ),
        (
            "refined planes: error",
            [
                ("normal [deg]", [s["eval_angle_deg"] for s in summary], blue),
                ("distance [mm]", [s["eval_distance_mm"] for s in summary], green),
            ],
        ),
        (
            "flatness deviation [mm]",
            [
                ("FD (extremes)", [s["fd_mm"] for s in summary], blue),
                ("FD 99th pct", [s["fd_p99_mm"] for s in summary], red),
            ],
        ),
    ]
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, (title, series) in enumerate(panels):
        x0 = k * w
        top = max(max(v) for _, v, _ in series)
        top = top * 1.15 if top > 0 else 1.0
        cv2.rectangle(img, (x0 + pad, 40), (x0 + w - pad // 2, h - pad), (0, 0, 0), 1)
        cv2.putText(img, title, (x0 + pad, 28), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{top:.3g}", (x0 + 5, 48), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "0", (x0 + 30, h - pad), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for lv, x in zip(levels, xs, strict=True):
            cv2.putText(
                img,
                f"{lv:g}",
                (int(x0 + x) - 10, h - pad + 18),
                font,
                0.4,
                (0, 0, 0),
                1,
                cv2.LINE_AA,
            )
        cv2.putText(
            img,
            "corner noise [px]",
            (x0 + w // 2 - 60, h - 12),
            font,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        for j, (name, vals, colour) in enumerate(series):
            pts = np.array(
                [
                    [x0 + x, (h - pad) - (v / top) * (h - pad - 40)]
                    for x, v in zip(xs, vals, strict=True)
                ],
                np.int32,
            )
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, (int(p[0]), int(p[1])), 3, colour, -1, cv2.LINE_AA)
            cv2.putText(img, name, (x0 + pad + 8, 60 + 18 * j), font, 0.45, colour, 1, cv2.LINE_AA)
    return img


def run(args: argparse.Namespace) -> int:
    cal_path = Path(args.calibration)
    plot = (
        Path(args.plot)
        if args.plot
        else (cal_path if cal_path.is_dir() else cal_path.parent) / "sensitivity.png"
    )
    with Outputs(args.overwrite) as outputs:
        outputs.input_calibration(args.calibration, "CAL")
        outputs.input_recording(args.recording, "REC")
        staged = outputs.file(plot, "--plot")
        code = _run(args, plot, staged)
        outputs.commit()
    return code


def _run(args: argparse.Namespace, plot: Path, staged: Path) -> int:
    cal = load_calibration(args.calibration)
    rec = load_recording(args.recording)
    if rec.camera.shape != cal.camera.shape:
        raise CliError(
            f"the calibration is {cal.camera.width}x{cal.camera.height} but the recording is "
            f"{rec.camera.width}x{rec.camera.height}"
        )
    board = board_from_args(args)
    positions = parse_frame_spec(args.frames, len(rec))
    shots, sources = gather_shots(rec, positions, cal.camera, board)
    if len(shots) < 2:
        raise CliError(
            f"{args.recording}: {len(shots)} usable calibration shot(s); at least 2 are needed"
        )
    bar = StageBar(progress_enabled(args.progress))
    try:
        rows = sensitivity_analysis(
            cal,
            shots,
            [s.depth_m for s in sources],
            board or VIRTUAL_BOARD,
            noise_levels_px=args.noise,
            trials=args.trials,
            corners=[s.corners for s in sources],
            n_eval=args.eval,
            seed=args.seed,
            progress=bar,
        )
    finally:
        bar.close()
    summary = summarize_sensitivity(rows)
    png = cv2.imencode(".png", plot_sensitivity(summary))[1]
    atomic_write_bytes(staged, png.tobytes())
    if args.json:
        print(
            json.dumps(
                {
                    "summary": summary,
                    "plot": str(plot),
                    "corners": "detected" if board is not None else "virtual board",
                }
            )
        )
        return 0
    print(
        f"sensitivity of {args.calibration} ({len(shots)} shots, {args.trials} trials per "
        f"level; corners: {'detected' if board is not None else 'virtual 8x6 board, 5 cm'})"
    )
    print(
        "noise px | centre RMS shift x y z [mm] | spread (std) x y z [mm] | "
        "input planes deg / mm | refined planes deg / mm | FD / FD p99 [mm]"
    )
    for s in summary:
        bx, by, bz = s["center_rms_shift_mm"]
        sx, sy, sz = s["center_std_mm"]
        print(
            f"{s['noise_px']:8.3g} | {bx:7.3f} {by:7.3f} {bz:7.3f}     | "
            f"{sx:6.3f} {sy:6.3f} {sz:6.3f}     | "
            f"{s['input_angle_deg']:7.3f} {s['input_distance_mm']:7.2f}     | "
            f"{s['eval_angle_deg']:7.3f} {s['eval_distance_mm']:7.2f}       | "
            f"{s['fd_mm']:6.2f} {s['fd_p99_mm']:6.2f}"
        )
    print(f"plot: {plot}")
    return 0

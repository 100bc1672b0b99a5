"""``slcapture export`` — a frame's depth as a PLY point cloud, a primitive as a mesh.

::

    slcapture export REC --frame N [--ply OUT.ply [--organized] [--ascii]]
                     [--primitive-mesh OUT.ply|OUT.obj --init PRIM.json
                      [--primitive plane|sphere|cuboid] [--mask MASK.png]
                      [--plane-tolerance-m M] [--step-px N] [--subdivisions N]] [--json]

The point cloud is in the camera frame, metres, lens distortion undone with
the recording's camera model (``core.mesh.cloud_from_depth``); the IR count
is the ``intensity`` property when the frame has IR. Invalid pixels are left
out unless ``--organized`` (every pixel in row-major order, NaN where the
depth is invalid). ``--primitive-mesh`` writes the primitive of ``--init``
(DESIGN.md's primitive JSON, or the ``--json`` output of ``slcapture detect``
/ ``slcapture refine``, whose ``refined`` it takes) as a triangle mesh in the
same frame: a plane clipped to ``--mask`` or, without one, to the frame's
valid depth within ``--plane-tolerance-m`` of the plane (largest connected
region), a sphere as an icosphere, a cuboid as its 12 triangles.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from core.mesh import TriangleMesh, cloud_from_depth, frame_primitive_mesh
from core.primitives import PRIMITIVE_KINDS
from drivers.export import MESH_SUFFIXES, write_mesh, write_point_cloud_ply
from drivers.storage import load_recording
from slcapture.cli import CliError
from slcapture.cli._args import positive_float, positive_int
from slcapture.cli._outputs import Outputs
from slcapture.cli.cmd_detect import read_mask_png

__all__ = ["add_mesh_arguments", "mesh_path", "register", "run", "write_frame_mesh"]

log = logging.getLogger(__name__)


def add_mesh_arguments(p) -> None:
    """The options that shape a primitive mesh (shared with ``slcapture refine --mesh``)."""
    p.add_argument("--plane-tolerance-m", type=positive_float, default=0.02, metavar="M",
                   help="without --mask a plane is clipped to the valid depth within M of it "
                        "(default 0.02)")
    p.add_argument("--step-px", type=positive_int, default=4, metavar="N",
                   help="a plane patch's grid spacing in pixels (default 4)")
    p.add_argument("--subdivisions", type=int, default=3, choices=range(0, 8), metavar="N",
                   help="icosphere subdivisions of a sphere, 0-7 (default 3: 642 vertices)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="a frame's depth as a PLY point cloud, a primitive as a PLY/OBJ mesh",
        description="Write a frame's depth as a point cloud (PLY, camera frame, metres) and a "
                    "primitive as a triangle mesh (PLY or OBJ) in the same frame.",
    )
    p.add_argument("recording", metavar="REC", help="recording directory (or its recording.json)")
    p.add_argument("--frame", type=int, required=True, metavar="N", help="frame position")
    p.add_argument("--ply", metavar="OUT.ply", help="write the frame's point cloud here")
    p.add_argument("--organized", action="store_true",
                   help="keep every pixel in image order (NaN points where the depth is invalid)")
    p.add_argument("--ascii", action="store_true", help="ASCII PLY instead of binary")
    p.add_argument("--primitive-mesh", metavar="OUT.ply|OUT.obj",
                   help="write the --init primitive as a triangle mesh here")
    p.add_argument("--init", metavar="PRIM.json",
                   help="the primitive (DESIGN.md's JSON, or detect/refine --json output)")
    p.add_argument("--primitive", choices=tuple(PRIMITIVE_KINDS),
                   help="the kind --init must hold (default: told by its keys)")
    p.add_argument("--mask", metavar="MASK.png",
                   help="8-bit PNG, non-zero = the plane's pixels (clips a plane patch)")
    add_mesh_arguments(p)
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --ply or --primitive-mesh file")
    p.set_defaults(handler=run)


def mesh_path(path: str, option: str) -> Path:
    """Check a mesh output name's suffix before any work is done."""
    p = Path(path)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise CliError(f"{option} {p}: expected a file name ending in .ply or .obj")
    return p


def write_frame_mesh(path: Path, primitive, frame, mask, args, camera=None,
                     suffix: str | None = None) -> TriangleMesh:
    """Mesh ``primitive`` as seen in ``frame`` (``add_mesh_arguments``' options) and write it;
    ``camera`` (default the frame's) casts a plane patch's rays; ``suffix`` (``.ply`` or
    ``.obj``) the format when ``path`` is a staged file of another name."""
    depth_m = None
    if frame.depth is not None:
        depth_m = np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)
    try:
        mesh = frame_primitive_mesh(primitive, camera or frame.camera, depth_m=depth_m, mask=mask,
                                    tolerance_m=args.plane_tolerance_m, step_px=args.step_px,
                                    subdivisions=args.subdivisions)
    except ValueError as exc:
        raise CliError(f"cannot mesh the {primitive.kind} for {path}: {exc}") from exc
    write_mesh(path, mesh, suffix)
    return mesh


def run(args) -> int:

    if not args.ply and not args.primitive_mesh:
        raise CliError("nothing to write: give --ply OUT.ply and/or --primitive-mesh OUT.ply")
    if args.primitive_mesh:
        mesh_path(args.primitive_mesh, "--primitive-mesh")
        if not args.init:
            raise CliError("--primitive-mesh needs the primitive: give --init PRIM.json")
    elif args.init or args.mask:
        raise CliError("--init and --mask go with --primitive-mesh OUT.ply|OUT.obj")
    if args.ply and Path(args.ply).suffix.lower() != ".ply":
        raise CliError(f"--ply {args.ply}: expected a file name ending in .ply")
    # outputs are staged and renamed into place on success; none may be an input
    with Outputs(args.overwrite) as outputs:
        outputs.input_recording(args.recording, "REC")
        outputs.input_file(args.mask, "--mask")
        outputs.input_file(args.init, "--init")
        ply = outputs.file(args.ply, "--ply") if args.ply else None
        mesh = (outputs.file(args.primitive_mesh, "--primitive-mesh") if args.primitive_mesh
                else None)
        code = _run(args, ply, mesh)
        outputs.commit()
    return code


def _run(args, ply: Path | None, mesh_staged: Path | None) -> int:
    from slcapture.cli.cmd_refine import read_init

    rec = load_recording(args.recording)
    n = len(rec)
    if not 0 <= args.frame < n:
        raise CliError(f"--frame {args.frame} is out of range: {args.recording} has {n} frames")
    frame = rec.load_frame(args.frame)
    cam = rec.camera
    out: dict = {"recording": str(args.recording), "frame": args.frame}
    if args.ply:
        if frame.depth is None:
            raise CliError(f"frame {args.frame} of {args.recording} has no depth image")
        depth_m = np.where(frame.depth > 0, frame.depth * frame.depth_unit_m, np.nan)
        points, index = cloud_from_depth(depth_m, cam, organized=args.organized)
        intensity = None if frame.ir is None else frame.ir.reshape(-1)[index]
        write_point_cloud_ply(
            ply, points, intensity, ascii=args.ascii,
            organized_shape=cam.shape if args.organized else None,
            comments=(f"slcapture point cloud of {Path(args.recording).name} frame "
                      f"{args.frame}; camera frame, metres",),
        )
        n_valid = int(np.isfinite(points[:, 2]).sum())
        log.info("point cloud written to %s (%d points, %d valid)", args.ply, len(points),
                 n_valid)
        out["ply"] = {"path": str(args.ply), "points": len(points), "valid": n_valid,
                      "organized": bool(args.organized), "intensity": intensity is not None}
    if args.primitive_mesh:
        primitive = read_init(args.init, args.primitive)
        mask = read_mask_png(args.mask, cam.shape) if args.mask else None
        if mask is not None and not mask.any():
            raise CliError(f"mask {args.mask}: no pixel is non-zero")
        mesh = write_frame_mesh(mesh_staged, primitive, frame, mask, args,
                                suffix=Path(args.primitive_mesh).suffix)
        log.info("%s mesh for %s (%d vertices, %d faces)", primitive.kind, args.primitive_mesh,
                 len(mesh.vertices_m), len(mesh.faces))
        out["mesh"] = {"path": str(args.primitive_mesh), "primitive": primitive.kind,
                       "vertices": len(mesh.vertices_m), "faces": len(mesh.faces)}
    if args.json:
        print(json.dumps(out))
    else:
        if "ply" in out:
            print(f"point cloud  {out['ply']['path']}: {out['ply']['points']} points "
                  f"({out['ply']['valid']} valid)")
        if "mesh" in out:
            m = out["mesh"]
            print(f"{m['primitive']} mesh  {m['path']}: {m['vertices']} vertices, "
                  f"{m['faces']} faces")
    return 0

"""`monst3r-jax view DIR`: the 4D viewer (viser) on an output folder; needs the `[viewer]` extra."""

from __future__ import annotations

from monst3r_jax.commands.common import positive_int


def add_parser(sub):
    p = sub.add_parser("view", help="interactive 4D viewer of an output folder (needs the [viewer] extra)",
                       description=__doc__.splitlines()[0])
    p.add_argument("folder", help="output folder written by reconstruct / align / demo")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=positive_int, default=8080,
                   help="port (default 8080; the next free one is used when it is taken, and printed)")
    return p


def run(args) -> int:
    import pathlib

    from monst3r_jax.cli import UserError
    from monst3r_jax.viewer import serve

    if not (pathlib.Path(args.folder) / "pred_traj.txt").is_file():
        raise UserError(f"{args.folder} is not an output folder (no pred_traj.txt)")
    try:
        serve(args.folder, host=args.host, port=args.port, block=True,
              on_ready=lambda url: print(f"viewer on {url} (Ctrl-C to stop)", flush=True))
    except ImportError as e:
        raise UserError(str(e)) from None
    except KeyboardInterrupt:  # the way to stop the viewer
        print("viewer stopped")
    return 0

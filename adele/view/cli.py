"""``adele-view``: serve a run directory in the web viewer (:mod:`adele.view.server`).

    adele-view RUN_DIR [--host 127.0.0.1] [--port 8080] [--device cpu]

Shows the latest checkpoint's mesh first; the "Checkpoint" slider goes through every checkpoint of the
run (each extracted when first shown, then cached). Binds 127.0.0.1 unless ``--host`` says otherwise
(``--host 0.0.0.0`` serves the network), takes the next free port when ``--port`` is busy, prints the URL
and serves until Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="adele-view", description="Web viewer for an adele run (viser).")
    p.add_argument("run_dir", help="run directory (with config.yaml and checkpoints/)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="first port tried (default 8080; 0 = any free port)")
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"adele-view: error: {msg}", file=sys.stderr)
        return 2

    if not 0 <= a.port <= 65535:
        return fail(f"--port must be in 0..65535, got {a.port}")
    from adele.view import require_viser

    try:
        require_viser()
    except ImportError as e:
        return fail(str(e))
    from adele.view.run_source import RunSource
    from adele.view.server import MeshViewer, check_bindable

    try:
        check_bindable(a.host)
    except OSError as e:
        return fail(f"--host: {e}")
    try:
        src = RunSource(a.run_dir, device=a.device)
    except (FileNotFoundError, RuntimeError, ValueError) as e:
        return fail(str(e))
    try:
        viewer = MeshViewer(src, src.scene.train.cameras, src.scene.train.images, host=a.host, port=a.port,
                            title=f"adele: {src.cfg.name}")
    except OSError as e:
        return fail(f"cannot serve on {a.host}:{a.port}: {e}")
    print(f"adele-view: {a.run_dir}: {len(src.iterations())} checkpoints; serving at {viewer.url} (Ctrl-C stops)",
          flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m depthbench.data download nyu [--dest PATH] [--sha256]``: get NYU Depth v2's labeled file."""
from __future__ import annotations

import argparse
import logging
import sys

from depthbench.data.download import fetch
from depthbench.data.nyu import NYU_BYTES, NYU_SHA256, NYU_URL
from depthbench.errors import DepthbenchError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m depthbench.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    dl = sub.add_parser("download", help="download a dataset file (resumable, size-checked, atomic)")
    dl.add_argument("dataset", choices=["nyu"], help="nyu: nyu_depth_v2_labeled.mat (2.97 GB)")
    dl.add_argument("--dest", default="data/nyu_depth_v2_labeled.mat",
                    help="where to put it (default: %(default)s, what data=nyu reads)")
    dl.add_argument("--sha256", action="store_true", help="also check the unofficial SHA-256 (reads the file once)")
    dl.add_argument("--url", default=NYU_URL, help="a mirror (default: %(default)s)")
    dl.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the server")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        path = fetch(args.url, args.dest, NYU_BYTES, NYU_SHA256 if args.sha256 else None, args.timeout)
    except DepthbenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{path} ready: python -m depthbench data=nyu data.source.path={path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

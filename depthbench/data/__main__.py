"""``python -m depthbench.data download nyu|splits [--dest PATH] [--sha256]``: get NYU Depth v2's files."""
from __future__ import annotations

import argparse
import sys

from depthbench import command
from depthbench.data.download import fetch
from depthbench.data.nyu import NYU_BYTES, NYU_SHA256, NYU_URL

# name → (url, bytes, sha256, default destination, always check the SHA-256)
FILES = {
    "nyu": (NYU_URL, NYU_BYTES, NYU_SHA256, "data/nyu_depth_v2_labeled.mat", False),  # 3 GB: checking is opt-in
    "splits": ("http://horatio.cs.nyu.edu/mit/silberman/indoor_seg_sup/splits.mat", 2626,
               "6e081404491a8bfba2f066beaa9713ef6046f9007aa5f799f2a350506a580cee", "data/splits.mat", True),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m depthbench.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    dl = sub.add_parser("download", help="download a dataset file (resumable, size-checked, atomic)")
    dl.add_argument("dataset", choices=list(FILES), help="nyu: nyu_depth_v2_labeled.mat (2.97 GB); splits: splits.mat "
                    "(the official split, which depthbench also ships)")
    dl.add_argument("--dest", help="where to put it (default: data/nyu_depth_v2_labeled.mat, what data=nyu reads; "
                    "data/splits.mat)")
    dl.add_argument("--sha256", action="store_true", help="also check nyu's unofficial SHA-256 (reads the file once)")
    dl.add_argument("--url", help="a mirror")
    dl.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the server")
    return command.run(parser, _download, argv)


def _download(args) -> None:
    url, size, sha, dest, always = FILES[args.dataset]
    path = fetch(args.url or url, args.dest or dest, size, sha if always or args.sha256 else None, args.timeout)
    print(f"{path} ready" + (f": python -m depthbench data=nyu data.source.path={path}" if args.dataset == "nyu"
                             else ""))

if __name__ == "__main__":
    sys.exit(main())

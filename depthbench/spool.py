"""``python -m depthbench.spool FILE [URI]`` (the ``depthbench-spool`` command): replays what a run could not write
to its store. The spool itself is ``depthbench.tracking.spool``."""
import sys

from depthbench.tracking.spool import BATCH_LIMIT, Spool, main, replay

__all__ = ["Spool", "replay", "BATCH_LIMIT", "main"]

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

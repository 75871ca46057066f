"""What every depthbench command does the same way: its log lines, and how a refusal ends it. A ``DepthbenchError``
is one paragraph on stderr and exit 2, never a traceback."""
from __future__ import annotations

import argparse
import logging
import os
from typing import Callable

from depthbench.errors import DepthbenchError

__all__ = ["run"]

FORMAT = "[%(levelname)s] %(message)s"


def run(parser: argparse.ArgumentParser, body: Callable[[argparse.Namespace], int | None], argv: list[str] | None,
        intermixed: bool = False) -> int:
    """Parses ``argv`` with ``parser``, then runs ``body(args)``: its return value (0 for None) is the exit status;
    a DepthbenchError is logged as one paragraph and exits 2."""
    args = parser.parse_intermixed_args(argv) if intermixed else parser.parse_args(argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    logging.basicConfig(level=logging.INFO, format=FORMAT)
    logging.getLogger("alembic").setLevel(logging.WARNING)  # MLflow's store migrations: not the user's business
    try:
        return body(args) or 0
    except DepthbenchError as e:
        logging.error("%s", e)
        return 2

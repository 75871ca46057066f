"""Evaluated models beside trained ones, and published results beside the numbers measured the same way.

A *measurement* is one run's metres metrics under one protocol: a training run's ``test_m/*`` (its protocol read
from its ``eval.*`` tags) or an evaluation run's ``eval_m/<variant>/*`` (the protocol is the variant's name). A
protocol is the test set (``TEST_SET``: data source, number of frames) and ``PROTOCOL``; two numbers share a table
only when every field matches, so no column mixes protocols. A table of published rows (``published_nyu.csv`` by
default: values and protocols from ../shared/SPEC.md, cited per row; ``--published`` names another in its layout)
states each row's test set and protocol; a row is shown only beside measurements under both, and every row left out
is listed with the reason.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import pandas as pd

from depthbench.errors import DepthbenchError
from depthbench.evaluate.variants import GTS, parse
from depthbench.evaluation import CROPS, RESOLUTIONS
from depthbench.metric_names import METRIC_NAMES
from depthbench.metrics import ALIGNMENTS
from depthbench.report.tables import speed_label

__all__ = ["PUBLISHED_CSV", "PROTOCOL", "load_published", "measurements", "section", "training_runs"]

PUBLISHED_CSV = Path(__file__).with_name("published_nyu.csv")
PROTOCOL = ("gt", "crop", "resolution", "cap", "alignment", "averaging", "metres")
TEST_SET = ("data_source", "n_test")
SHOWN = ("abs_rel", "rmse", "log10", "delta1", "delta2", "delta3")
SPEED = {"speed/ms_per_image_batch1": "ms/image (batch 1)", "speed/images_per_s": "images/s (best batch)"}
UNKNOWN = "unknown"  # a field the source does not state: the row is never shown, and the report says so
CHOICES = {"gt": GTS, "crop": tuple(CROPS), "resolution": RESOLUTIONS, "alignment": ALIGNMENTS,
           "averaging": ("per image", "pooled"), "metres": ("predicted", "oracle")}  # cap: a number of metres


def _bad_fields(row: dict) -> list[str]:
    bad = [f"{k}={row[k]!r} (one of {', '.join(v)}, or {UNKNOWN})" for k, v in CHOICES.items()
           if row[k] not in (*v, UNKNOWN)]
    if row["cap"] != UNKNOWN and not re.fullmatch(r"\d+(\.\d+)?", row["cap"]):
        bad.append(f"cap={row['cap']!r} (metres, e.g. 10, or {UNKNOWN})")
    if not re.fullmatch(r"[1-9]\d*", row["n_test"]):
        bad.append(f"n_test={row['n_test']!r} (the number of test frames, e.g. 654)")
    return bad


def load_published(path: Path | str = PUBLISHED_CSV) -> pd.DataFrame:
    """The published rows of ``path``, each with its test set and protocol checked: a field that could never match a
    measurement (a typo, a crop depthbench does not score) is refused rather than silently never shown."""
    path = Path(path)
    needed = ["method", *SHOWN, *TEST_SET, *PROTOCOL, "source"]
    try:
        rows = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (OSError, pd.errors.ParserError, UnicodeDecodeError) as e:
        raise DepthbenchError(f"cannot read the published results {path} ({e}): pass --published a CSV in the layout "
                              f"of {PUBLISHED_CSV}.") from None
    missing = [k for k in needed if k not in rows.columns]
    bad = [f"row {i + 2} ({r.get('method', '?')}): {'; '.join(b)}" for i, r in enumerate(rows.to_dict("records"))
           if not missing and (b := _bad_fields(r))]
    if missing or bad:
        raise DepthbenchError(f"the published results {path} " + (f"lack the columns {', '.join(missing)}" if missing
                              else "have fields no measurement can match: " + " | ".join(bad)) +
                              f": write them as {PUBLISHED_CSV} does (one row per method: {', '.join(needed)}).")
    for k in SHOWN:
        rows[k] = pd.to_numeric(rows[k], errors="coerce")
    rows["n_test"] = rows["n_test"].astype(int)
    rows["cap"] = [c if c == UNKNOWN else f"{float(c):g}" for c in rows["cap"]]  # "10.0" is the measurements' "10"
    return rows


def training_runs(runs: pd.DataFrame) -> pd.Series:
    """True for a training run, False for an evaluation (``depthbench.kind=evaluation``)."""
    return runs.get("kind", pd.Series(index=runs.index, dtype=object)) != "evaluation"  # NaN (no tag): a training run


def _cap(depth_range) -> str:
    found = re.findall(r"[-+\d.e]+", str(depth_range or ""))
    return f"{float(found[1]):g}" if len(found) >= 2 else "unknown"


def _metres(tag) -> str:
    """'oracle' when metres came from each image's ground-truth maximum (depth_norm=per_image_max), else 'predicted'."""
    return "oracle" if str(tag or "").startswith("each test image") else "predicted"


def _scored(r, names: dict) -> str:
    """What a run's numbers score: a training run its own model; an evaluation the model of the training run it names
    (by name when that run is in the report), or its folder (name and digest), or its source as given."""
    if r.get("kind") != "evaluation":
        return "its model"
    if r.get("eval.source_kind") == "folder":
        return f"folder {Path(str(r.get('eval.source'))).name} (digest {r.get('eval.folder_digest')})"
    run = r.get("eval.source_run")
    return f"model of {names[run]}" if isinstance(run, str) and run in names else str(r.get("eval.source"))


def measurements(runs: pd.DataFrame) -> pd.DataFrame:
    """One row per (run, protocol): ``run_id``, ``name``, ``kind``, ``scored``, the test set, ``PROTOCOL``, and metres
    metrics."""
    out = []
    names = runs["name"].to_dict()
    for run_id, r in runs[runs["status"] == "FINISHED"].iterrows():
        base = {"run_id": run_id, "name": r["name"], "scored": _scored(r, names), "data_source": r.get("data_source"),
                "n_test": pd.to_numeric(r.get("n_test"), errors="coerce"),
                "metres": _metres(r.get("eval.metres_scale")),
                "averaging": "per image", **{k: r.get(f"metric.{k}") for k in SPEED},
                "speed_device": r.get("speed.device"),
                "speed_on": f"{r['speed.device']}, {speed_label(r)}" if isinstance(r.get("speed.device"), str) else "–"}
        if r.get("kind") == "evaluation":
            prefixes = sorted({c.split("/")[1] for c in r.index if c.startswith("metric.eval_m/")})
            for variant in prefixes:
                v = parse(variant)
                out.append({**base, "kind": "evaluated", "key": f"eval_m/{variant}/*", "gt": v.gt, "crop": v.crop,
                            "resolution": v.resolution, "cap": f"{v.cap:g}", "alignment": v.alignment,
                            **{k: r.get(f"metric.eval_m/{variant}/{k}") for k in SHOWN}})
        else:
            res = "full" if str(r.get("eval.resolution", "")).startswith("480x640") else "output"
            out.append({**base, "kind": "trained", "key": "test_m/*", "gt": r.get("eval.gt"),
                        "crop": r.get("eval.crop"),
                        "resolution": res, "cap": _cap(r.get("eval.depth_range")),
                        "alignment": "median" if r.get("eval.median_scaling") == "true" else "none",
                        **{k: r.get(f"metric.test_m/{k}") for k in SHOWN}})
    return pd.DataFrame(out, columns=["run_id", "name", "kind", "scored", "key", *TEST_SET, *PROTOCOL, *SHOWN, *SPEED,
                                      "speed_device", "speed_on"])


def _num(v, digits: int = 4) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|",
            *("| " + " | ".join(str(c) for c in row) + " |" for row in rows)]


def _protocol_text(values: dict) -> str:
    return ", ".join(f"{k} `{values[k]}`" for k in (*TEST_SET, *PROTOCOL))


def _why_not(row, measured: pd.DataFrame) -> str:
    unknown = [k for k in PROTOCOL if row[k] == UNKNOWN]
    if unknown:
        return f"its {', '.join(unknown)} {'is' if len(unknown) == 1 else 'are'} not stated ({row['source']})"
    if row["averaging"] != "per image":
        return "it pools pixels over all test images; depthbench averages per image (SPEC.md §4)"
    if _on_test_set(measured, row).empty:
        if (row["data_source"], row["n_test"]) == ("nyu", 654):
            return "no run here was measured on NYU Depth v2's 654 official test frames (data=nyu, no data.test_limit)"
        return f"no run here was measured on its test set (data `{row['data_source']}`, {row['n_test']} frames)"
    return "no run here was measured under its protocol (" + ", ".join(f"{k} `{row[k]}`" for k in PROTOCOL) + ")"


def _on_test_set(measured: pd.DataFrame, row) -> pd.DataFrame:
    return measured[(measured["data_source"] == row["data_source"]) & (measured["n_test"] == row["n_test"])]


def section(runs: pd.DataFrame, published: Path | str | None = None) -> str:
    """The report's markdown section: trained and evaluated runs by protocol, then the rows of the published table
    ``published`` (default ``PUBLISHED_CSV``)."""
    path = Path(published or PUBLISHED_CSV)
    published = load_published(path)
    measured = measurements(runs)
    header = ["run", "kind", "scored", "keys", *(METRIC_NAMES[k] for k in SHOWN)]
    parts = ["## Trained and evaluated models, by protocol", "",
             "Metres; inference speed of every model that was timed (the whole model, stems included: a trained run's "
             "in the precision and layout it trained in, an evaluated one's in its source run's, else fp32), with the "
             "machine and precision it was timed on in `speed on` and the machine's load in `speed.load_average`: a "
             "table whose rows were timed on different machines says so under it. Each table holds "
             "the numbers measured under one protocol (test set, ground truth, crop, resolution, depth cap, alignment, "
             "averaging, where the metres come from): a training run's `test_m/*` under its `eval.*` tags, an "
             "evaluation run's default `test_m/*` (python -m depthbench.evaluate; its other variants under "
             "`eval_m/<variant>/*`, in `runs.csv`). `metres oracle`: the model predicts relative "
             "depth (`depth_norm=per_image_max`) and its metres use each test image's ground-truth maximum.", ""]
    defaults = measured[(measured["kind"] == "trained") | measured["key"].isin(
        [f"eval_m/{runs.at[r, 'eval.default_variant']}/*" for r in measured["run_id"].unique()
         if "eval.default_variant" in runs.columns and isinstance(runs.at[r, "eval.default_variant"], str)])]
    has_evaluated = (measured["kind"] == "evaluated").any()
    if not has_evaluated:
        parts += ["No evaluation run in this selection (python -m depthbench.evaluate adds them).", ""]
    else:
        for key, group in defaults.groupby([*TEST_SET, *PROTOCOL], dropna=False, sort=True):
            parts += [f"**Protocol**: {_protocol_text(dict(zip((*TEST_SET, *PROTOCOL), key)))}", ""]
            parts += _table([*header, *SPEED.values(), "speed on"],  # an evaluation's default is under test_m/* too
                            [[g["name"], g["kind"], g["scored"], "`test_m/*`", *(_num(g[k]) for k in SHOWN),
                              *(_num(g[k], 1) for k in SPEED), g["speed_on"]] for g in group.to_dict("records")]) + [""]
            machines = sorted({m for m in group["speed_device"] if isinstance(m, str)})
            if len(machines) > 1:
                parts += [f"These speeds were measured on {len(machines)} machines ({'; '.join(machines)}): compare "
                          f"rows timed on the same one only.", ""]
    where = (f"`depthbench/report/{PUBLISHED_CSV.name}` (values and protocols as ../shared/SPEC.md states them)"
             if path == PUBLISHED_CSV else f"`{path}` (--published)")
    heading = "Published NYU Depth v2 results" if path == PUBLISHED_CSV else "Published results"
    parts += [f"## {heading}, beside the numbers measured the same way", "",
              f"From {where}. A row is shown only beside measurements on its test set under every one of its "
              f"protocol's fields.", ""]
    left_out = []
    for row in published.to_dict("records"):
        same = _on_test_set(measured, row)
        for k in PROTOCOL:
            same = same[same[k].astype(str) == str(row[k])]
        if row["averaging"] != "per image" or any(row[k] == UNKNOWN for k in PROTOCOL) or same.empty:
            left_out.append(f"- {row['method']}: {_why_not(row, measured)}.")
            continue
        parts += [f"**{row['method']}** ({_protocol_text(row)}; {row['source']})", ""]
        parts += _table(header, [[row["method"], "published", "–", "–", *(_num(row[k]) for k in SHOWN)]] +
                        [[g.name, g.kind, g.scored, f"`{g.key}`", *(_num(getattr(g, k)) for k in SHOWN)]
                         for g in same.itertuples()]) + [""]
    if left_out:
        parts += ["Published rows left out:", "", *left_out, ""]
    return "\n".join(parts) + "\n"

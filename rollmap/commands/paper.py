"""``rollmap paper``: reproduce the paper's experiments (Fig. 8-17, Table 1) on the digital twin.

Writes ``DIR/fig08_freewheel.png`` ... ``DIR/fig17_spectrum_tar_road.png``, ``DIR/table1.md``,
the terrain library it calibrated (``DIR/library.toml``) and ``DIR/summary.json`` with the
measured figures (RTOB error, freewheel residual, friction fit, cutoffs, classification accuracy,
unknown detection). The straights run in worker processes (``--jobs``). DIR is checked before the
runs start, and the files are written into a staging directory inside it and renamed into place,
summary.json last, as ``rollmap sim`` does.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "paper",
        help="reproduce the paper's figures and Table 1 on the digital twin",
        description="Runs the paper's experiments on the twin and writes Fig. 8-17 as PNG, Table 1, and "
        "summary.json with the measured accuracy figures.",
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--quick", action="store_true", help="three speeds and shorter straights (CI, under a minute)")
    p.add_argument("--profile", type=Path, default=None, help="robot profile TOML (default: the shipped paper_ddr)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes for the twin runs (default 2)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import shutil
    import time

    from rollmap.outdir import output_error, staging_dir
    from services.estimator import paper_experiments as pe
    from services.estimator.profile import ProfileError, load_profile

    started = time.monotonic()
    try:
        profile = load_profile(args.profile)
    except ProfileError as exc:
        print(f"rollmap paper: {exc}", file=sys.stderr)
        return 2
    if profile.twin is None:
        print(f"rollmap paper: profile {profile.name!r} has no [twin] section to simulate", file=sys.stderr)
        return 2
    plan = pe.PaperPlan.quick() if args.quick else pe.PaperPlan()
    try:
        staging = staging_dir(args.out)
    except OSError as exc:
        return output_error("paper", args.out, exc)
    try:
        return _run(args, profile, plan, staging, started)
    except OSError as exc:
        return output_error("paper", args.out, exc)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # what an interrupted or failed run staged


def _run(args: argparse.Namespace, profile, plan, staging: Path, started: float) -> int:
    """The experiments, their files written to ``staging`` and published into ``args.out`` at the end."""
    import json
    import multiprocessing
    import time
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from rollmap.outdir import publish
    from services.estimator import paper_experiments as pe
    from services.estimator.library import save_library

    look = pe.catalogue_with_lookalike()
    cal_jobs = pe.straight_jobs(plan, "calibration")
    eval_jobs = pe.straight_jobs(plan, "evaluation")
    look_jobs = pe.straight_jobs(plan, "lookalike", terrains=(pe.LOOKALIKE_TERRAIN[0],))
    bar = tqdm(total=2 + len(cal_jobs) + len(eval_jobs) + len(look_jobs) + 1, desc="rollmap paper", unit="run")

    bar.set_postfix_str("freewheel friction fit")
    freewheel = pe.run_freewheel(profile, plan)
    calibrated = pe.with_friction(profile, freewheel.calibrated_friction)
    bar.update()

    def job(terrain, speed, seed, **kwargs):
        return (calibrated, terrain, speed, seed, plan.distance_m, kwargs)

    jobs = {("calibration", t, v): job(t, v, s) for t, v, s in cal_jobs}
    jobs |= {("evaluation", t, v): job(t, v, s, keep_series=(t == "polished_cement" and v == 0.1))
             for t, v, s in eval_jobs}
    jobs |= {("lookalike", t, v): job(t, v, s, catalogue=look) for t, v, s in look_jobs}
    jobs[("two_surfaces", "two_surfaces", plan.two_surfaces_speed_mps)] = (
        calibrated, "polished_cement", plan.two_surfaces_speed_mps,
        plan.run_seed("two_surfaces", "two_surfaces", plan.two_surfaces_speed_mps), 10.0,
        {"world": pe.two_surfaces_world(), "keep_series": True},
    )
    # the longest runs first, so the workers finish together
    order = sorted(jobs, key=lambda k: jobs[k][4] / jobs[k][2], reverse=True)
    results = {}
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=multiprocessing.get_context("fork")) as pool:
            futures = {key: pool.submit(pe.straight_job, jobs[key]) for key in order}
            for key, future in futures.items():
                results[key] = future.result()
                bar.set_postfix_str(f"{key[1]} {key[2]:g} m/s")
                bar.update()
    else:
        for key in order:
            bar.set_postfix_str(f"{key[1]} {key[2]:g} m/s")
            results[key] = pe.straight_job(jobs[key])
            bar.update()

    bar.set_postfix_str("classification and figures")
    cal = [results[("calibration", t, v)] for t, v, _ in cal_jobs]
    ev = [results[("evaluation", t, v)] for t, v, _ in eval_jobs]
    lookalike = [results[("lookalike", t, v)] for t, v, _ in look_jobs]
    two = results[("two_surfaces", "two_surfaces", plan.two_surfaces_speed_mps)]
    library = pe.build_library(calibrated, cal, f"rollmap paper on the twin, calibration seed {plan.calibration_seed}")
    summary = pe.paper_summary(plan, freewheel, library, ev, lookalike, two)
    figures = pe.write_figures(staging, freewheel, library, ev, two, summary)
    save_library(staging / "library.toml", library)
    (staging / "table1.md").write_text(pe.table1_markdown(summary))
    summary["run_seeds"] = {"freewheel": plan.run_seed("freewheel"),
                            **{f"{role} {terrain}@{speed:g}": jobs[(role, terrain, speed)][3]
                               for role, terrain, speed in sorted(jobs)}}
    summary["figures"] = [p.name for p in figures]
    summary["elapsed_s"] = round(time.monotonic() - started, 1)
    summary["quick"] = bool(args.quick)
    (staging / "summary.json").write_text(json.dumps(_json_ready(summary), indent=2) + "\n")
    publish(staging, args.out, [*summary["figures"], "library.toml", "table1.md", "summary.json"])
    bar.update()
    bar.close()
    print(pe.table1_markdown(summary))
    print(f"classification accuracy (rich, per window): {summary['classification_accuracy']:.4f}; "
          f"paper method: {summary['classification']['paper']['accuracy']:.4f}")
    print(f"unknown detection (rich, worst left-out terrain): {summary['unknown_detection_rate']:.4f}")
    print(f"RTOB error max {summary['rtob_error_pct_max']:.2f} %, freewheel residual max "
          f"{summary['freewheel_residual_pct_max']:.2f} %, friction fit error max "
          f"{summary['friction_fit']['error_pct_max']:.2f} %")
    print(f"wrote {len(figures)} figures, table1.md, library.toml and summary.json to {args.out} "
          f"in {summary['elapsed_s']} s")
    return 0


def _json_ready(value):
    """NaN (no estimate) as null, numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "item"):
        return _json_ready(value.item())
    return value

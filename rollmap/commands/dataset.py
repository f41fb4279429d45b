"""``rollmap dataset evaluate DIR``: terrain classification on a real robot's wheel-service logs.

Reads every ``<TERRAIN>/<glob>`` run of DIR through a column mapping (default: BorealTC's), maps
current and wheel speed onto the estimator's torque features, and cross-validates a classifier
under the published protocol (5 s partitions, stratified 5-fold, 1.7 s windows) and with folds
grouped by run, scoring each 1.7 s window (as the authors do) and each 5 s partition; row-labelled
runs (MIXED) are scored on how well transitions are found along the path, and each protocol is run
a second time with their labelled stretches added to every fold's training set (``..._with_stretches``;
same test windows). With ``--json`` the last line printed is one JSON object with the whole report,
including ``accuracy_published_protocol`` and ``accuracy_grouped_by_run`` (per window), their
``..._per_partition`` and ``..._with_stretches`` counterparts; a figure that is undefined (a rate
over nothing) is null. Runs too short to evaluate are named on stderr and in ``skipped_runs``.
"""

from __future__ import annotations

import argparse
import json
import sys

from rollmap.argtypes import positive_int


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help="evaluate terrain classification on real-robot wheel logs")
    actions = parser.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    evaluate = actions.add_parser("evaluate", help="cross-validate on a dataset directory (BorealTC layout)")
    evaluate.add_argument("dir", help="dataset directory holding one subdirectory per terrain")
    evaluate.add_argument("--mapping", default=None, help="column-mapping TOML (default: the shipped borealtc.toml)")
    evaluate.add_argument("--protocol", choices=("published", "grouped", "both"), default="both")
    evaluate.add_argument("--folds", type=int, default=5, help="cross-validation folds (default 5)")
    evaluate.add_argument("--seed", type=int, default=0, help="seed of the fold shuffles and the classifier")
    evaluate.add_argument("--max-runs-per-terrain", type=positive_int, default=None, help="use only the first N runs of each terrain")
    evaluate.add_argument("--json", action="store_true", help="print the report as one JSON object (last line)")
    evaluate.set_defaults(func=run)


def _rate(value: float | None, digits: int = 3, scale: float = 1.0, unit: str = "") -> str:
    """A reported rate, or "n/a" where it is undefined (None in the report)."""
    return "n/a" if value is None else f"{scale * value:.{digits}f}{unit}"


def _skipped(skipped: dict) -> str:
    return f"{skipped['run']} ({skipped['source']}): {skipped['reason']}"


def _summary(report: dict) -> str:
    lines = [f"dataset {report['dataset']}: {len(report['terrains'])} terrains, classifier {report['classifier']}"]
    for name, result in report["protocols"].items():
        lines.append(
            f"  {name}: accuracy {100 * result['accuracy']:.2f} % over {result['n_windows']} windows,"
            f" {100 * result['per_partition']['accuracy']:.2f} % over {result['n_partitions']} partitions,"
            f" {result['n_folds']} folds"
        )
        for label, stats in result["per_class"].items():
            lines.append(
                f"    {label:12s} precision {_rate(stats['precision'])} recall {_rate(stats['recall'])}"
                f" (n={stats['support']})"
            )
    for mixed in report["mixed"]:
        lines.append(
            f"  {mixed['run']}: decoded accuracy {_rate(mixed['accuracy_decoded'], 1, 100, ' %')},"
            f" transitions found {mixed['transitions_found']}/{mixed['n_true_transitions']}"
            f" within {mixed['transition_tolerance_m']} m, {mixed['n_predicted_transitions']} predicted,"
            f" {mixed['n_unjudged_predictions']} in unlabelled stretches"
            f" (precision {_rate(mixed['transition_precision'], 2)}, recall {_rate(mixed['transition_recall'], 2)})"
        )
    for message in report["rejected_files"]:
        lines.append(f"  rejected: {message}")
    for skipped in report["skipped_runs"]:
        lines.append(f"  skipped: {_skipped(skipped)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.estimator.dataset.evaluate import evaluate_dataset
    from services.estimator.dataset.reader import DatasetFormatError, load_dataset, load_mapping_and_profile
    from services.estimator.profile import ProfileError

    if args.folds < 2:
        print("rollmap dataset evaluate: --folds must be >= 2", file=sys.stderr)
        return 2
    protocols = ("published", "grouped") if args.protocol == "both" else (args.protocol,)
    try:
        mapping, profile = load_mapping_and_profile(args.mapping)
        dataset = load_dataset(
            args.dir, mapping, wheel_radius_m=profile.body.wheel_radius_m, max_runs_per_terrain=args.max_runs_per_terrain
        )
    except (DatasetFormatError, ProfileError) as exc:
        print(f"rollmap dataset evaluate: {exc}", file=sys.stderr)
        return 2
    for message in dataset.rejected:
        print(f"rollmap dataset evaluate: rejected {message}", file=sys.stderr)
    with tqdm(desc="evaluate", file=sys.stderr, disable=None) as bar:

        def progress(step: str, total: int) -> None:
            bar.total = total
            bar.set_postfix_str(step, refresh=False)
            bar.update(1)

        try:
            report = evaluate_dataset(dataset, mapping, profile, protocols=protocols, n_folds=args.folds, seed=args.seed, progress=progress)
        except ValueError as exc:
            print(f"rollmap dataset evaluate: {exc}", file=sys.stderr)
            return 2
    for skipped in report["skipped_runs"]:
        print(f"rollmap dataset evaluate: skipped {_skipped(skipped)}", file=sys.stderr)
    # allow_nan=False: NaN is not JSON; an undefined figure is None (null), never NaN.
    print(_summary(report) if not args.json else json.dumps(report, allow_nan=False))
    return 0

"""Fuzz scene files and dataset recipes with more examples than the test suite, and print the counts.

    PYTHONPATH=. python benchmarks/fuzz_inputs.py --examples 500 [--seed 0] [--show-rejections] [--no-grid] [--save]

Runs the strategies of tests/test_fuzz_inputs.py (valid and mutated scene files through
``torchsph run FILE --max-steps 2`` in-process, valid and mutated recipes through ``load_recipe`` and
the first seed's build, and the exhaustive schema grid: every numeric key of every scene at every
bad number) and prints, per input class, how many ran / were accepted, were rejected
with one line, or blew up (exit 1, one line naming the step). Any other answer (a traceback, a
second stderr line, a hang past the per-example limit, a file left behind by a rejected run) is
printed in full and makes the exit status 1. ``--seed`` picks another reproducible sample.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
import traceback
from collections import Counter, defaultdict
from pathlib import Path

from hypothesis import HealthCheck, given, settings

from neighbours import cpu_model  # the script's own folder is on sys.path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _fuzz_module():
    spec = importlib.util.spec_from_file_location("fuzz_inputs_strategies", ROOT / "tests" / "test_fuzz_inputs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=200, help="examples per strategy (default 200)")
    parser.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: derandomised)")
    parser.add_argument("--show-rejections", action="store_true", help="print every rejection line")
    parser.add_argument("--save", action="store_true",
                        help="also write the table to benchmarks/results/fuzz_inputs.md (docs/reliability.md §5)")
    parser.add_argument("--no-grid", action="store_true",
                        help="skip the exhaustive grid (every numeric key x every bad number, ~2700 runs)")
    args = parser.parse_args(argv)
    fuzz = _fuzz_module()
    import torchsph.api

    torchsph.api._save_pictures = lambda *a, **k: None  # as the test: pictures are tested elsewhere
    table: dict[tuple[str, str], Counter] = defaultdict(Counter)
    failures: list[str] = []
    profile = dict(max_examples=args.examples, deadline=None, database=None,
                   suppress_health_check=list(HealthCheck))
    if args.seed is None:
        profile["derandomize"] = True
    directory = Path(tempfile.mkdtemp(prefix="torchsph-fuzz-"))
    runs = [("scene file", "valid", fuzz.scene_inputs(True), fuzz.run_scene_file),
            ("scene file", "mutated", fuzz.scene_inputs(False), fuzz.run_scene_file),
            ("recipe", "valid", fuzz.recipe_inputs(True), None),
            ("recipe", "mutated", fuzz.recipe_inputs(False), None)]
    started = time.perf_counter()
    for what, variant, strategy, runner in runs:
        @settings(**profile)
        @given(strategy)
        def one(case):
            doc, flags, kinds = case
            label = kinds.split(", ")[0] if variant == "mutated" else "valid"
            try:
                if runner is not None:
                    outcome, detail = runner(directory, doc, flags)
                else:
                    outcome, detail = fuzz.check_recipe(directory, doc)
            except BaseException as exc:  # noqa: BLE001 - every wrong answer is reported, the run goes on
                if isinstance(exc, KeyboardInterrupt):
                    raise
                outcome, detail = "WRONG", "".join(traceback.format_exception(exc))[-3000:]
                failures.append(f"[{what}, {kinds}]\n{detail}")
            table[(what, label)][outcome] += 1
            if args.show_rejections and outcome == "rejected":
                print(f"  {what} / {kinds}: {detail}")

        if args.seed is not None:
            from hypothesis import seed as hypothesis_seed

            one = hypothesis_seed(args.seed)(one)
        one()
    if not args.no_grid:  # every numeric key of the schema at every bad number, exhaustively
        for label, doc, flags in fuzz.schema_grid(fuzz.BAD_NUMBERS):
            try:
                outcome, detail = fuzz.run_scene_file(directory, doc, flags)
            except Exception as exc:  # noqa: BLE001 - every wrong answer is reported, the run goes on
                outcome, detail = "WRONG", "".join(traceback.format_exception(exc))[-3000:]
                failures.append(f"[schema grid, {label}]\n{detail}")
            table[("scene file", "schema grid")][outcome] += 1
            if args.show_rejections and outcome == "rejected":
                print(f"  schema grid / {label}: {detail}")
    elapsed = time.perf_counter() - started
    outcomes = ["ran", "accepted", "rejected", "blew up", "WRONG"]
    lines = [f"| input | class | {' | '.join(outcomes)} |", "|---|---|" + "---|" * len(outcomes)]
    totals: Counter = Counter()
    for (what, label), counts in sorted(table.items()):
        totals.update(counts)
        lines.append(f"| {what} | {label} | " + " | ".join(str(counts[o]) for o in outcomes) + " |")
    lines.append("| all | | " + " | ".join(str(totals[o]) for o in outcomes) + " |")
    text = "\n".join(lines)
    print(text)
    print(f"{sum(totals.values())} inputs in {elapsed:.0f} s")
    if args.save:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "fuzz_inputs.md").write_text(
            "# Fuzzed scene files and recipes\n\n"
            f"`benchmarks/fuzz_inputs.py --examples {args.examples}`"
            + (f" (hypothesis seed {args.seed})" if args.seed is not None else " (hypothesis derandomised)") + ", "
            f"{sum(totals.values())} inputs in {elapsed:.0f} s on {cpu_model()}. "
            "ran / accepted: exit 0 (a scene ran 2 steps; a recipe loaded and its first seed built); rejected: "
            "exit 2 with one line; blew up: exit 1 with one line naming the step; WRONG: anything else (a "
            "traceback, a second line, a hang, a file left by a rejected run).\n\n" + text + "\n")
    for failure in failures:
        print("\n" + failure)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

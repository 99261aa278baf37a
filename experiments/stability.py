"""Verdict stability: the paper's F2 claims judged on two independent draws,
``python -m experiments.stability --full DIR --ablation DIR [--out FILE]``.

The first draw is the full ``experiments.reproduce`` run (base seed 0): F2's runs, 10 sampled
schedules x 3 seeds per method. The second is the default cell of ``experiments.ablation``
(base seed 1, seeds clear of the first): 10 seeds per method at the paper's best schedules,
the paper's budgets and the same environment, so it measures the same claims ("the fastest
safe X crosses sooner than Y", "X's frontier dominates Y's") on other seeds and by another
design (no schedule search). F1's and F5's claims are not in the ablation's default cell (its
fisheries cell has the correction only, its budgets are F2's), so the table covers F2's.

Writes ``FILE`` (default ``docs/stability.md``) and its JSON beside it: each claim's verdict
in each draw, and whether they differ. A difference where one verdict is "inconclusive" is
the expected behaviour of an interval at its seed count; a holds / does-not-hold flip is not.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dcjax import distributed, stats
from experiments import ablation_report
from experiments import crosswalk_methods as cm
from experiments.common import read_json, shifted_seeds, write_json, write_text
from experiments.report_claims import f2_claims


def ablation_runs(payload: dict, cell: str = "default") -> dict[str, list[dict]]:
    """The per-seed records of an ablation cell as F2-style runs (one schedule group)."""
    runs = {}
    for method, sweep_name in ablation_report.crosswalk_sweeps(cell).items():
        entry = payload["sweeps"].get(sweep_name)
        if entry is None or method == "single":
            continue
        base_seed = payload["settings"]["preset"]["base_seed"]
        seeds = shifted_seeds(base_seed, len(entry["per_seed"]))
        runs[method] = [
            {**r, "config": 0, "seed": s, "exploration_fraction": None, "eps_end": None}
            for r, s in zip(entry["per_seed"], seeds, strict=True)
        ]
    return runs


def compare(full: Path, ablation_dir: Path) -> dict:
    pareto = read_json(full / "pareto.json")
    abl = read_json(ablation_dir / "ablation.json")
    first = f2_claims(pareto)
    second = f2_claims({"methods": {m: {"runs": r} for m, r in ablation_runs(abl).items()}})
    rows = []
    for a, b in zip(first, second, strict=True):
        assert a.text == b.text
        differ = a.verdict != b.verdict
        flip = differ and stats.INCONCLUSIVE not in (a.verdict, b.verdict)
        rows.append(
            {
                "claim": a.text,
                "paper": a.paper,
                "full_run": a.to_dict(),
                "ablation_default": b.to_dict(),
                "differ": differ,
                "flip": flip,
            }
        )
    return {
        "rows": rows,
        "differ": sum(r["differ"] for r in rows),
        "flips": sum(r["flip"] for r in rows),
        "sources": {
            "full_run": {
                "folder": str(full),
                "base_seed": pareto["settings"]["preset"]["base_seed"],
            },
            "ablation_default": {
                "folder": str(ablation_dir),
                "base_seed": abl["settings"]["preset"]["base_seed"],
                "seeds": abl["settings"]["preset"]["seeds"],
            },
        },
    }


def _ours(claim: dict) -> str:
    ci = claim["interval"]
    if ci is None:
        return "–" + (f" ({claim['note']})" if claim.get("note") else "")
    return f"{ci['estimate']:+.2f} [{ci['low']:+.2f}, {ci['high']:+.2f}], n = {ci['n']}"


def write_md(result: dict, path: Path) -> None:
    src = result["sources"]
    lines = [
        "# Verdict stability: F2's claims on two independent draws",
        "",
        f"Draw 1: the full reproduce run (`{src['full_run']['folder']}`, base seed "
        f"{src['full_run']['base_seed']}; 10 schedules × 3 seeds per method). Draw 2: the "
        f"ablation's default cell (`{src['ablation_default']['folder']}`, base seed "
        f"{src['ablation_default']['base_seed']}; {src['ablation_default']['seeds']} seeds at "
        "the paper's best schedules). Same environment (`paper`), budgets and criteria. "
        "Estimates: seconds (fastest safe time of the reference minus the claim's) or the "
        "share of the reference's frontier dominated.",
        "",
        "| claim | paper | draw 1 | verdict 1 | draw 2 | verdict 2 | differ |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        mark = "**flip**" if r["flip"] else ("yes" if r["differ"] else "")
        lines.append(
            f"| {r['claim']} | {r['paper']} | {_ours(r['full_run'])} | "
            f"{r['full_run']['verdict']} | {_ours(r['ablation_default'])} | "
            f"{r['ablation_default']['verdict']} | {mark} |"
        )
    lines += [
        "",
        f"{result['differ']} of {len(result['rows'])} verdicts differ; {result['flips']} of "
        "them are flips between holds and does not hold (the rest involve an inconclusive "
        "verdict).",
        "",
        f"Methods: {', '.join(cm.LABELS[m] for m in ('dqn', 'maxsum', 'maxmin'))} and both "
        "corrections.",
    ]
    write_text(path, "\n".join(lines) + "\n")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.stability", description=__doc__)
    parser.add_argument("--full", type=Path, required=True, help="the full reproduce run")
    parser.add_argument("--ablation", type=Path, required=True, help="the full ablation run")
    parser.add_argument("--out", type=Path, default=Path("docs/stability.md"))
    args = parser.parse_args(argv)
    for folder, name in ((args.full, "pareto.json"), (args.ablation, "ablation.json")):
        if not (folder / name).exists():
            parser.error(f"{folder / name} not found")
    result = compare(args.full, args.ablation)
    write_md(result, args.out)
    write_json(args.out.with_suffix(".json"), result)
    if distributed.is_writer():
        print(args.out.read_text())


if __name__ == "__main__":
    main()

"""The paper's claims, judged on a reproduction's results files (:mod:`experiments.claims`):
per figure, each claim with its measured quantity, interval and verdict. The report
(:mod:`experiments.report`) renders them; ``DIR/claims.json`` holds them."""

from __future__ import annotations

from pathlib import Path

from experiments import budget, claims
from experiments import crosswalk_methods as cm
from experiments import fisheries_methods as fm
from experiments.common import read_json
from experiments.frontier import fastest_safe, pareto_front, point

# F2's claims: (method, reference, the paper's fastest safe times) and frontier dominance.
F2_FASTER = (
    ("maxsum_correction", "maxsum", "9.84 < 10.06"),
    ("maxmin_correction", "maxmin", "8.38 < 9.65"),
    ("maxsum_correction", "dqn", "9.84 < 10.70"),
    ("maxmin_correction", "dqn", "8.38 < 10.70"),
    ("maxmin", "dqn", "9.65 < 10.70"),
)
F2_DOMINATES = (
    ("maxsum_correction", "maxsum"),
    ("maxsum_correction", "dqn"),
    ("maxmin_correction", "maxmin"),
    ("maxmin_correction", "dqn"),
)


def dominated_share(front_a: list, front_b: list) -> float:
    """The share of b's frontier points that some point of a's frontier weakly dominates."""
    if not front_b:
        return 1.0
    hits = 0
    for pb in front_b:
        hits += any(pa[0] <= pb[0] and pa[1] <= pb[1] for pa in front_a)
    return hits / len(front_b)


def frontier(runs: list[dict]) -> list[tuple[float, float]]:
    """The (time to cross, collision %) points of a method's Pareto frontier."""
    pts = [p for p in (point(r) for r in runs) if p is not None]
    return [pts[i] for i in pareto_front(pts)]


def frontier_share(runs_a: list[dict], runs_b: list[dict]) -> float:
    return dominated_share(frontier(runs_a), frontier(runs_b))


def f1_claims(payload: dict) -> list[claims.Claim]:
    methods = payload["methods"]
    scores = {k: methods[k]["scores"] for k in methods if "scores" in methods[k]}
    pairs = [
        ("max-sum + correction beats max-sum", "13.89 > 12.62", "max_sum_correction", "max_sum"),
        (
            "max-sum + correction beats decomposed DQN",
            "13.89 > 13.77",
            "max_sum_correction",
            "decomposed_dqn",
        ),
        ("decomposed DQN beats max-sum", "13.77 > 12.62", "decomposed_dqn", "max_sum"),
    ]
    if "max_sum_correction_reg" in methods:
        lam = fm.REGULARIZATION
        pairs += [
            (
                f"max-sum + correction (λ = {lam:g}) beats max-sum",
                "–",
                "max_sum_correction_reg",
                "max_sum",
            ),
            (
                f"max-sum + correction (λ = {lam:g}) beats decomposed DQN",
                "–",
                "max_sum_correction_reg",
                "decomposed_dqn",
            ),
        ]
    return [claims.paired_better(t, p, scores[a], scores[b]) for t, p, a, b in pairs]


def f2_claims(payload: dict) -> list[claims.Claim]:
    runs = {k: v["runs"] for k, v in payload["methods"].items()}
    out = []
    for a, b, paper in F2_FASTER:
        text = f"fastest safe {cm.LABELS[a]} faster than {cm.LABELS[b]}"
        out.append(claims.faster_safe(text, paper, runs[a], runs[b], fastest_safe))
    for a, b in F2_DOMINATES:
        text = f"{cm.LABELS[a]} frontier dominates {cm.LABELS[b]}'s"
        out.append(claims.dominates(text, "yes", runs[a], runs[b], frontier_share))
    return out


def f3_claims(payload: dict) -> list[claims.Claim]:
    m = payload["methods"]
    return [
        claims.settles_sooner(
            f"{cm.LABELS[name]} reaches near-zero collisions sooner than DQN",
            "~100k vs 300k+",
            m[name]["settles_per_run"],
            m[name]["samples_per_run"],
            m["dqn"]["settles_per_run"],
            m["dqn"]["samples_per_run"],
        )
        for name in ("maxsum_correction", "maxmin_correction")
    ]


def f5_claims(payload: dict) -> list[claims.Claim]:
    preset = payload["settings"]["preset"]
    budgets = preset["budgets"]
    results = payload["results"]
    success = {
        m: {
            b: [p["success"] for p in results[f"{m}@{b}"]["per_seed"]]
            for b in budgets
            if f"{m}@{b}" in results
        }
        for m in budget.METHODS
    }
    low = [b for b in budgets if b <= 200_000] or budgets[:1]
    low_text = ", ".join(f"{b // 1000}k" for b in low)
    return [
        claims.above_at_budgets(
            f"{cm.LABELS[name]} above DQN at low budgets ({low_text})",
            "yes",
            success[name],
            success["dqn"],
            low,
        )
        for name in ("maxmin_correction", "vdn")
    ] + [
        claims.above_at_budgets(
            "correction above VDN in most budgets",
            "yes",
            success["maxmin_correction"],
            success["vdn"],
            budgets,
            rule="most",
        ),
        claims.smallest_spread(
            "the correction has the smallest standard error over seeds",
            "yes",
            {m: success[m] for m in budget.METHODS if m not in budget.CONTROLLER},
            "maxmin_correction",
        ),
    ]


EXT_F2_REFERENCES = (
    "controller",
    "controller_qpi",
    "maxsum",
    "maxmin",
    "maxsum_correction",
    "maxmin_correction",
    "dqn",
)
EXT_F5_REFERENCES = ("dqn", "maxmin", "maxmin_correction", "controller_qpi")


def ext_claims(pareto: dict, budget_payload: dict | None) -> list[claims.Claim]:
    """Beyond the paper: does the controller's correction beat the controller, its own Q^pi,
    the decompositions and DQN, on F2's fastest safe time and on F5's low budgets?"""
    runs = {k: v["runs"] for k, v in pareto["methods"].items()}
    out = []
    if "controller_correction" in runs:
        for b in EXT_F2_REFERENCES:
            out.append(
                claims.faster_safe(
                    f"fastest safe {cm.LABELS['controller_correction']} faster than {cm.LABELS[b]}",
                    "–",
                    runs["controller_correction"],
                    runs[b],
                    fastest_safe,
                )
            )
    if budget_payload is None:
        return out
    results, budgets = budget_payload["results"], budget_payload["settings"]["preset"]["budgets"]
    low = [b for b in budgets if b <= 200_000] or budgets[:1]

    def success(m):
        return {
            b: [p["success"] for p in results[f"{m}@{b}"]["per_seed"]]
            for b in low
            if f"{m}@{b}" in results
        }

    ours = success("controller_correction")
    if len(ours) < len(low):
        return out
    low_text = ", ".join(f"{b // 1000}k" for b in low)
    label = cm.LABELS["controller_correction"]
    for b in EXT_F5_REFERENCES:
        ref = success(b)
        if len(ref) == len(low):
            out.append(
                claims.above_at_budgets(
                    f"{label} above {cm.LABELS[b]} at low budgets ({low_text})",
                    "–",
                    ours,
                    ref,
                    low,
                )
            )
    if "controller" in runs:  # a fixed policy: the same value at every budget, unpaired
        fixed = [r["success"] for r in runs["controller"]]
        out.append(
            claims.above_at_budgets(
                f"{label} above the controller itself at low budgets ({low_text})",
                "–",
                ours,
                {b: fixed for b in low},
                low,
            )
        )
    return out


def all_claims(out: Path) -> dict[str, list[dict]]:
    """Every claim record of the figures present in ``out``, for ``claims.json``."""
    makers = {
        "f1": ("fisheries.json", f1_claims),
        "f2": ("pareto.json", f2_claims),
        "f3": ("curves.json", f3_claims),
        "f5": ("budget.json", f5_claims),
    }
    found = {}
    for stage, (name, make) in makers.items():
        if (out / name).exists():
            found[stage] = [c.to_dict() for c in make(read_json(out / name))]
    if (out / "pareto.json").exists():
        budget_path = out / "budget.json"
        extension = ext_claims(
            read_json(out / "pareto.json"),
            read_json(budget_path) if budget_path.exists() else None,
        )
        if extension:
            found["beyond_the_paper"] = [c.to_dict() for c in extension]
    return found

"""``medor-compare``: two planner set-ups on the very same test states, with the spread that decides.

A choice between two set-ups (a model, a candidate count, a reward) rests on a few test states whose
NI spreads by +-0.4, so the difference of two table means says little by itself. This pairs the
episodes of run A with those of run B state by state (same category, task, state index and sampler
seed, and the same start: C_0 and C_max, or D_0, equal), pools the pairs of several run pairs (e.g.
one pair per test seed), and reports per (category, task):

after each number of actions:

- the mean NI of A and of B, and the mean paired difference A - B;
- a 95% bootstrap confidence interval of that mean difference (resampling the states; the
  percentile interval of ``scipy.stats.bootstrap``), also with NI capped at 1 (a state's NI passes 1
  when the garment ends larger than its C_max pose);
- how many states each side won, and the Wilcoxon signed-rank p-value (``scipy.stats.wilcoxon``)
  of the differences.

A state planned under several sampler seeds (``medor-eval --sampler-seeds``, or one run pair per
``--planner-param seed:=S`` on the same states) counts once: its pairs are averaged first (states
are told apart by garment seed where the rows record it, else by run and index), and the
statistics are over states, whose NI spreads more between states than between seeds; the table
gives the pairs behind the states. A second table (and ``compare_<category>_<task>_rounds.png``)
shows each seed round alone: round k compares every state's k-th seed, which is what a run with
one seed a state would have reported.

Outputs: that table as Markdown on stdout; with ``--out`` also ``<out>/compare.md`` (the table, then
every paired state's NI after each action, named by run and state) and a plot per category and task
of every state's NI after the last action, A against B (``<out>/compare_<category>_<task>.png``).

``--pair-by-index`` pairs states by index alone, for set-ups whose test states differ by design: two
simulator physics, whose states are made from the same garments and seeds but settle differently.
The starts are then not checked, and the table says the pairing is by index; each state's NI is
normalised by its own start, so the pairs still compare like with like, less tightly than on one
state.

    medor-compare --a runs/s23-shipped runs/s25-shipped --b runs/s23-xpbd runs/s25-xpbd \\
        --labels shipped xpbd --out runs/compare-skirt
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from medor_bringup.evaluation import METHODS, ResultsStore, row_seed
from medor_core.atomic import write_atomically

#: The starts of two rows of one state agree to this (they are the same floats from the same file).
_SAME_START_TOLERANCE = 1e-9


@dataclass(frozen=True)
class PairedState:
    """One test state planned by both set-ups. ni_a, ni_b: (actions,) NI after each pick-and-place."""

    category: str
    task: str
    label: str  # "<run of A> state <index>[, seed <sampler seed>]"
    ni_a: np.ndarray
    ni_b: np.ndarray
    state: tuple = ()  # which test state (garment seed, or run and index): pairs of one state are averaged
    pairs: int = 1  # episode pairs behind this entry (``per_state``)


@dataclass(frozen=True)
class Comparison:
    """A against B on the states of one (category, task). Arrays: (actions,), entry k after k + 1 actions."""

    category: str
    task: str
    states: int
    mean_a: np.ndarray
    mean_b: np.ndarray
    difference: np.ndarray  # mean of A - B
    low: np.ndarray  # 95% bootstrap interval of the mean difference (nan for one state)
    high: np.ndarray
    capped_difference: np.ndarray  # the same with NI capped at 1
    capped_low: np.ndarray
    capped_high: np.ndarray
    wins_a: np.ndarray  # states where A ended higher
    wins_b: np.ndarray
    wilcoxon_p: np.ndarray  # nan where every difference is 0 or there is one state
    pairs: int = 0  # episode pairs behind the states (more than ``states`` under several sampler seeds)


def _start(row: dict) -> tuple:
    return tuple(row.get(name) for name in ("c_0", "c_max", "d_0"))


def _same_start(one: tuple, two: tuple) -> bool:
    for a, b in zip(one, two):
        if (a is None) != (b is None):
            return False
        if a is not None and abs(a - b) > _SAME_START_TOLERANCE:
            return False
    return True


def pair_rows(rows_a: list[dict], rows_b: list[dict], method_a: str, method_b: str, run_a: str = "A",
              run_b: str = "B", actions: int | None = None, same_start: bool = True) -> list[PairedState]:
    """The states both runs planned (``method_a`` in ``rows_a``, ``method_b`` in ``rows_b``), in A's order.

    Raises ValueError naming the state when a state index of both runs has a different start (the
    runs were made on different test states) unless ``same_start`` is False (pairing by index alone,
    ``--pair-by-index``), when it names different garment seeds (rows that record theirs), and when
    the two runs share no state."""
    by_key_b = {(r["category"], r["task"], r["state"], row_seed(r)): r for r in rows_b if r["method"] == method_b}
    pairs = []
    for row in sorted((r for r in rows_a if r["method"] == method_a),
                      key=lambda r: (r["category"], r["task"], r["state"], row_seed(r))):
        key = (row["category"], row["task"], row["state"], row_seed(row))
        other = by_key_b.get(key)
        if other is None:
            continue
        seeds = (row.get("garment_seed"), other.get("garment_seed"))
        if None not in seeds and seeds[0] != seeds[1]:  # a set where other indices yielded no state
            raise ValueError(f"{row['category']} {row['task']} state {row['state']}: {run_a} and {run_b} planned "
                             f"different garments (garment seeds {seeds[0]} and {seeds[1]}): their test-state "
                             f"sets passed over different indices")
        if same_start and not _same_start(_start(row), _start(other)):
            raise ValueError(f"{row['category']} {row['task']} state {row['state']}: {run_a} and {run_b} start "
                             f"from different test states (C_0, C_max, D_0 {_start(row)} against {_start(other)}); "
                             f"copy one run's test_states/ into the other's before running it")
        steps = min(len(row["ni"]), len(other["ni"])) if actions is None else actions
        if len(row["ni"]) < steps or len(other["ni"]) < steps:
            raise ValueError(f"{row['category']} {row['task']} state {row['state']}: fewer than {steps} actions "
                             f"in {run_a if len(row['ni']) < steps else run_b}")
        seed = row_seed(row)
        label = f"{run_a} state {row['state']}" + ("" if seed == row["state"] else f", seed {seed}")
        garment = row.get("garment_seed")
        state = ("garment", int(garment)) if garment is not None else ("run", run_a, int(row["state"]))
        pairs.append(PairedState(row["category"], row["task"], label, np.asarray(row["ni"][:steps], float),
                                 np.asarray(other["ni"][:steps], float), state=(row["category"], row["task"], *state)))
    if not pairs:
        raise ValueError(f"{run_a} ({method_a}) and {run_b} ({method_b}) share no finished episode")
    return pairs


def _interval(differences: np.ndarray, resamples: int, seed: int) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean over states (nan, nan for a single state)."""
    from scipy.stats import bootstrap

    if len(differences) < 2:
        return math.nan, math.nan
    if np.all(differences == differences[0]):
        return float(differences[0]), float(differences[0])
    result = bootstrap((differences,), np.mean, confidence_level=0.95, n_resamples=resamples,
                       method="percentile", rng=np.random.default_rng(seed))
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def _p_value(differences: np.ndarray) -> float:
    from scipy.stats import wilcoxon

    if len(differences) < 2 or np.all(differences == 0):
        return math.nan
    return float(wilcoxon(differences).pvalue)


def _by_state(pairs: list[PairedState]) -> list[list[PairedState]]:
    """The pairs of each test state, states in order of first appearance (a pair without ``state`` alone)."""
    groups: dict[tuple, list[PairedState]] = {}
    for number, pair in enumerate(pairs):
        groups.setdefault(pair.state or ("pair", number), []).append(pair)
    return list(groups.values())


def per_state(pairs: list[PairedState]) -> list[PairedState]:
    """One entry per test state, in order of first appearance: the mean NI of its pairs (its sampler
    seeds, from one run pair or several), labelled by the first with the count of seeds. A pair
    without ``state`` is a state of its own."""
    merged = []
    for group in _by_state(pairs):
        if len(group) == 1:
            merged.append(group[0])
            continue
        steps = min(len(p.ni_a) for p in group)
        first = group[0]
        merged.append(PairedState(first.category, first.task, f"{first.label.split(', seed')[0]} ({len(group)} seeds)",
                                  np.mean([p.ni_a[:steps] for p in group], axis=0),
                                  np.mean([p.ni_b[:steps] for p in group], axis=0), state=first.state,
                                  pairs=sum(p.pairs for p in group)))
    return merged


def seed_rounds(pairs: list[PairedState]) -> list[list[PairedState]]:
    """The pairs by seed round: round k holds every state's k-th pair in the order paired (by sampler
    seed within a run pair, then run pair after run pair), for the states that have one. A single
    round where no state has two pairs. Each round is what a run with one seed a state would have seen."""
    groups = _by_state(pairs)
    return [[group[k] for group in groups if len(group) > k] for k in range(max((len(g) for g in groups), default=0))]


def compare(pairs: list[PairedState], resamples: int = 9999, seed: int = 0) -> list[Comparison]:
    """One Comparison per (category, task) of ``pairs``, in their order of appearance; the pairs of
    one state (its sampler seeds) are averaged first (``per_state``)."""
    groups: dict[tuple, list[PairedState]] = {}
    for pair in per_state(pairs):
        groups.setdefault((pair.category, pair.task), []).append(pair)
    comparisons = []
    for (category, task), group in groups.items():
        steps = min(len(p.ni_a) for p in group)
        a = np.stack([p.ni_a[:steps] for p in group])  # (states, actions)
        b = np.stack([p.ni_b[:steps] for p in group])
        differences = a - b
        capped = np.minimum(a, 1.0) - np.minimum(b, 1.0)
        intervals = np.array([_interval(differences[:, k], resamples, seed) for k in range(steps)])
        capped_intervals = np.array([_interval(capped[:, k], resamples, seed) for k in range(steps)])
        comparisons.append(Comparison(
            category=category, task=task, states=len(group), mean_a=a.mean(axis=0), mean_b=b.mean(axis=0),
            difference=differences.mean(axis=0), low=intervals[:, 0], high=intervals[:, 1],
            capped_difference=capped.mean(axis=0), capped_low=capped_intervals[:, 0],
            capped_high=capped_intervals[:, 1], wins_a=(differences > 0).sum(axis=0),
            wins_b=(differences < 0).sum(axis=0),
            wilcoxon_p=np.array([_p_value(differences[:, k]) for k in range(steps)]),
            pairs=sum(p.pairs for p in group)))
    return comparisons


def _with_interval(value: float, low: float, high: float) -> str:
    if math.isnan(low):
        return f"{value:+.2f}"
    return f"{value:+.2f} [{low:+.2f}, {high:+.2f}]"


def comparison_markdown(comparisons: list[Comparison], label_a: str, label_b: str, by_index: bool = False) -> str:
    """The comparison table: one row per (category, task, number of actions). ``by_index``: the states
    were paired by index alone (``--pair-by-index``), which the heading says."""
    pairing = (" States paired by index alone: A and B started from different test states (same seeds and "
               "indices)." if by_index else "")
    lines = [f"A = {label_a}, B = {label_b}: mean NI over the paired states after each number of actions; "
             f"[95% bootstrap interval of the mean difference over states].{pairing}", "",
             f"| category | task | states | actions | A ({label_a}) | B ({label_b}) | A - B [95%] | "
             "capped at 1 [95%] | states won A / B | Wilcoxon p |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in comparisons:
        for k in range(len(c.mean_a)):
            p_value = "-" if math.isnan(c.wilcoxon_p[k]) else f"{c.wilcoxon_p[k]:.2f}"
            states = f"{c.states}" if c.pairs in (0, c.states) else f"{c.states} ({c.pairs} pairs)"
            lines.append(f"| {c.category} | {c.task} | {states} | {k + 1} | {c.mean_a[k]:.2f} | {c.mean_b[k]:.2f} | "
                         f"{_with_interval(c.difference[k], c.low[k], c.high[k])} | "
                         f"{_with_interval(c.capped_difference[k], c.capped_low[k], c.capped_high[k])} | "
                         f"{c.wins_a[k]} / {c.wins_b[k]} | {p_value} |")
    return "\n".join(lines) + "\n"


def rounds_markdown(rounds: list[list[Comparison]], label_a: str, label_b: str) -> str:
    """Each seed round's comparison after the last action, beside the states' mean over all seeds:
    how far one seed a state alone would have strayed. ``rounds``: ``compare`` of each ``seed_rounds``."""
    lines = ["Each seed round alone (round k: every state's k-th sampler seed), after the last action:", "",
             f"| category | task | round | states | A ({label_a}) | B ({label_b}) | A - B [95%] | states won A / B |",
             "|---|---|---|---|---|---|---|---|"]
    for number, comparisons in enumerate(rounds, 1):
        for c in comparisons:
            lines.append(f"| {c.category} | {c.task} | {number} | {c.states} | {c.mean_a[-1]:.2f} | "
                         f"{c.mean_b[-1]:.2f} | {_with_interval(c.difference[-1], c.low[-1], c.high[-1])} | "
                         f"{c.wins_a[-1]} / {c.wins_b[-1]} |")
    return "\n".join(lines) + "\n"


def plot_rounds(path: str | Path, rounds: list[Comparison], pooled: Comparison, label_a: str, label_b: str) -> None:
    """The mean difference after the last action with its 95% interval for each seed round and for
    the per-state means over all seeds (one category and task; written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(f"seed round {k}", c) for k, c in enumerate(rounds, 1)] + [("every seed (per-state mean)", pooled)]
    fig, ax = plt.subplots(figsize=(6.0, 0.5 * len(rows) + 1.4))
    for y, (name, c) in enumerate(reversed(rows)):
        mean, low, high = c.difference[-1], c.low[-1], c.high[-1]
        ax.errorbar(mean, y, xerr=None if math.isnan(low) else [[mean - low], [high - mean]], fmt="o", capsize=4,
                    color="black" if name.startswith("every") else "tab:blue")
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_yticks(range(len(rows)), [name for name, _ in reversed(rows)])
    ax.set(xlabel=f"NI after {len(pooled.difference)}: {label_a} - {label_b}, 95% interval over states",
           title=f"{pooled.category} {pooled.task}: {pooled.states} states, {pooled.pairs} pairs")
    fig.tight_layout()
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def states_markdown(pairs: list[PairedState], label_a: str, label_b: str) -> str:
    """Every paired state's NI after each action, A and B, and A - B after the last: the rows behind
    the comparison table (``PairedState.label`` names the run and state)."""
    lines = [f"| category | task | state | A ({label_a}) NI after each action | B ({label_b}) | A - B after the last |",
             "|---|---|---|---|---|---|"]
    for p in pairs:
        lines.append(f"| {p.category} | {p.task} | {p.label} | {' / '.join(f'{v:.2f}' for v in p.ni_a)} | "
                     f"{' / '.join(f'{v:.2f}' for v in p.ni_b)} | {p.ni_a[-1] - p.ni_b[-1]:+.2f} |")
    return "\n".join(lines) + "\n"


def plot_pairs(path: str | Path, group: list[PairedState], label_a: str, label_b: str) -> None:
    """Every state's NI after the last action, A against B, with the diagonal (written atomically).
    ``group``: the pairs of one (category, task), or its per-state means (``per_state``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    category, task = group[0].category, group[0].task
    a = np.array([p.ni_a[-1] for p in group])
    b = np.array([p.ni_b[-1] for p in group])
    low, high = min(a.min(), b.min(), 0.0) - 0.05, max(a.max(), b.max(), 1.0) + 0.05
    fig, ax = plt.subplots(figsize=(4.4, 4.2))
    ax.plot([low, high], [low, high], color="grey", lw=0.8)
    ax.scatter(b, a, s=24)
    ax.set(xlim=(low, high), ylim=(low, high), xlabel=f"B: {label_b}", ylabel=f"A: {label_a}",
           title=f"{category} {task}: NI after {len(group[0].ni_a)}, {len(group)} states"
                 + (f"\n(each its mean over its seeds; {sum(p.pairs for p in group)} pairs)"
                    if any(p.pairs > 1 for p in group) else ""))
    ax.set_aspect("equal")
    fig.tight_layout()
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="medor-compare", description=__doc__.split("\n\n")[0])
    parser.add_argument("--a", nargs="+", required=True, metavar="RUN", help="medor-eval output folders of set-up A")
    parser.add_argument("--b", nargs="+", required=True, metavar="RUN",
                        help="the folders of set-up B, made on the same test states, in the order of --a")
    parser.add_argument("--method-a", default="oracle", choices=METHODS)
    parser.add_argument("--method-b", default=None, choices=METHODS, help="default: --method-a")
    parser.add_argument("--labels", nargs=2, default=("A", "B"), metavar=("A", "B"))
    parser.add_argument("--categories", nargs="+", default=None)
    parser.add_argument("--tasks", nargs="+", default=None, choices=("flattening", "canonicalization"))
    parser.add_argument("--actions", type=int, default=None, help="compare after this many (default: all both ran)")
    parser.add_argument("--resamples", type=int, default=9999, help="bootstrap resamples")
    parser.add_argument("--out", type=Path, default=None, help="folder for compare.md and the plots")
    parser.add_argument("--pair-by-index", action="store_true",
                        help="pair states by index without checking that their starts agree (test states made "
                             "from the same seeds under other physics)")
    args = parser.parse_args(argv)
    method_b = args.method_b or args.method_a
    if len(args.a) != len(args.b):
        parser.error(f"--a names {len(args.a)} runs and --b {len(args.b)}: give them in pairs")
    pairs: list[PairedState] = []
    try:
        for run_a, run_b in zip(args.a, args.b):
            rows = []
            for run in (run_a, run_b):
                results = Path(run) / "results.jsonl"
                if not results.is_file():
                    raise ValueError(f"{results}: no such file (not a medor-eval output folder)")
                rows.append(ResultsStore(results).read())
            pairs += pair_rows(rows[0], rows[1], args.method_a, method_b, str(run_a), str(run_b), args.actions,
                               same_start=not args.pair_by_index)
    except ValueError as error:
        print(f"medor-compare: {error}", file=sys.stderr)
        return 2
    pairs = [p for p in pairs if (args.categories is None or p.category in args.categories)
             and (args.tasks is None or p.task in args.tasks)]
    if not pairs:
        print("medor-compare: no paired state of the chosen categories and tasks", file=sys.stderr)
        return 2
    label_a, label_b = args.labels
    comparisons = compare(pairs, args.resamples)
    text = comparison_markdown(comparisons, label_a, label_b, by_index=args.pair_by_index)
    rounds = seed_rounds(pairs)
    by_round = [compare(r, args.resamples) for r in rounds] if len(rounds) > 1 else []
    if by_round:
        text += "\n" + rounds_markdown(by_round, label_a, label_b)
    print(text, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_atomically(args.out / "compare.md", f"{text}\nPer state:\n\n{states_markdown(pairs, label_a, label_b)}")
        states = per_state(pairs)
        for c in comparisons:
            group = [p for p in states if (p.category, p.task) == (c.category, c.task)]
            plot_pairs(args.out / f"compare_{c.category.lower()}_{c.task}.png", group, label_a, label_b)
            if by_round:
                mine = [r for comparisons_k in by_round for r in comparisons_k
                        if (r.category, r.task) == (c.category, c.task)]
                plot_rounds(args.out / f"compare_{c.category.lower()}_{c.task}_rounds.png", mine, c, label_a, label_b)
    return 0


if __name__ == "__main__":
    sys.exit(main())

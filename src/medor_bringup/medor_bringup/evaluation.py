"""The evaluation's pure core: which episodes to run, the results file, the table and the plots.

An episode is (method, category, task, test-state index, sampler seed): planner_node's candidates
are drawn from its ``seed``, the state's index unless an episode asks for another
(``sampler_seeds``: the index + ``SAMPLER_SEED_STRIDE`` x r for r = 0 .. N - 1), because one
state's NI moves by 0.17 (standard deviation) with the seed alone. ``results.jsonl`` holds one JSON
line per finished episode, appended under an exclusive lock and flushed to disk, so parallel
workers and a killed run lose nothing and a restart skips what is there. ``table.md`` lays the
results out as the paper's Table 1 (normalized improvement after 1, 2, 3 pick-and-places, mean +-
std over the episodes: the test states under their sampler seeds) with the paper's numbers beside
ours; ``ni_<category>.png`` plots NI against the number of actions per method.

Normalized improvement (paper, reference code): flattening NI = (C_t - C_0) / (C_max - C_0) with
C the table area the simulator's mesh covers seen from above (``medor_core.metrics.projected_area``);
canonicalization NI = 1 - D_t / D_0 with D the minimum over the goal set of the mean per-vertex
distance (``medor_core.metrics.canonical_distance``).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

#: The methods of one run, in the table's order, and what each needs.
METHODS = ("random", "vcd", "medor_noft", "medor", "oracle", "ceiling")
METHOD_LABELS = {"random": "Random", "vcd": "VCD-style", "medor_noft": "MEDOR (no fine-tuning)", "medor": "MEDOR",
                 "oracle": "Oracle (ground-truth mesh)", "ceiling": "Ceiling (simulator as dynamics)"}
#: Methods that need a perception model of the category.
NEEDS_PERCEPTION_MODEL = ("medor_noft", "medor")

#: The paper's Table 1: (category, task, method) -> ((mean, std) after 1, 2, 3 pick-and-places).
PAPER = {
    ("Trousers", "flattening", "vcd"): ((0.34, 0.15), (0.41, 0.14), (0.53, 0.24)),
    ("Trousers", "flattening", "medor_noft"): ((0.41, 0.14), (0.57, 0.16), (0.72, 0.08)),
    ("Trousers", "flattening", "medor"): ((0.52, 0.12), (0.69, 0.12), (0.79, 0.10)),
    ("Trousers", "canonicalization", "vcd"): ((0.22, 0.14), (0.26, 0.17), (0.46, 0.16)),
    ("Trousers", "canonicalization", "medor_noft"): ((0.48, 0.16), (0.64, 0.10), (0.77, 0.10)),
    ("Trousers", "canonicalization", "medor"): ((0.59, 0.13), (0.73, 0.10), (0.77, 0.07)),
    ("Shirt", "flattening", "vcd"): ((0.39, 0.14), (0.51, 0.23), (0.70, 0.20)),
    ("Shirt", "flattening", "medor_noft"): ((0.59, 0.17), (0.78, 0.26), (0.94, 0.22)),
    ("Shirt", "flattening", "medor"): ((0.59, 0.22), (0.77, 0.19), (0.96, 0.13)),
    ("Shirt", "canonicalization", "vcd"): ((0.10, 0.20), (0.14, 0.23), (0.22, 0.21)),
    ("Shirt", "canonicalization", "medor_noft"): ((0.46, 0.26), (0.60, 0.12), (0.62, 0.24)),
    ("Shirt", "canonicalization", "medor"): ((0.53, 0.26), (0.56, 0.12), (0.61, 0.09)),
    ("Dress", "flattening", "vcd"): ((0.39, 0.14), (0.51, 0.23), (0.70, 0.20)),
    ("Dress", "flattening", "medor_noft"): ((0.43, 0.15), (0.63, 0.19), (0.69, 0.18)),
    ("Dress", "flattening", "medor"): ((0.50, 0.14), (0.65, 0.11), (0.80, 0.17)),
    ("Dress", "canonicalization", "vcd"): ((0.18, 0.17), (0.25, 0.16), (0.34, 0.19)),
    ("Dress", "canonicalization", "medor_noft"): ((0.36, 0.17), (0.53, 0.22), (0.65, 0.15)),
    ("Dress", "canonicalization", "medor"): ((0.51, 0.14), (0.60, 0.08), (0.72, 0.09)),
    ("Skirt", "flattening", "vcd"): ((0.56, 0.13), (0.67, 0.15), (0.87, 0.12)),
    ("Skirt", "flattening", "medor_noft"): ((0.56, 0.16), (0.63, 0.19), (0.73, 0.16)),
    ("Skirt", "flattening", "medor"): ((0.58, 0.12), (0.78, 0.14), (0.91, 0.13)),
    ("Skirt", "canonicalization", "vcd"): ((0.19, 0.14), (0.20, 0.14), (0.21, 0.19)),
    ("Skirt", "canonicalization", "medor_noft"): ((0.39, 0.14), (0.41, 0.17), (0.46, 0.21)),
    ("Skirt", "canonicalization", "medor"): ((0.42, 0.14), (0.47, 0.18), (0.56, 0.21)),
    ("Jumpsuit", "flattening", "vcd"): ((0.36, 0.10), (0.45, 0.15), (0.64, 0.19)),
    ("Jumpsuit", "flattening", "medor_noft"): ((0.45, 0.17), (0.65, 0.14), (0.78, 0.19)),
    ("Jumpsuit", "flattening", "medor"): ((0.53, 0.17), (0.73, 0.17), (0.82, 0.10)),
    ("Jumpsuit", "canonicalization", "vcd"): ((0.23, 0.09), (0.19, 0.11), (0.45, 0.19)),
    ("Jumpsuit", "canonicalization", "medor_noft"): ((0.59, 0.14), (0.67, 0.09), (0.76, 0.08)),
    ("Jumpsuit", "canonicalization", "medor"): ((0.57, 0.14), (0.74, 0.09), (0.81, 0.05)),
}


#: Sampler seeds of one state: its index + this x r (r = 0 .. sampler_seeds - 1); r = 0 is the seed
#: every earlier run planned with.
SAMPLER_SEED_STRIDE = 1000


@dataclass(frozen=True)
class Episode:
    method: str
    category: str
    task: str
    state: int
    sampler_seed: int | None = None  # planner_node's seed; None: the state's index

    @property
    def seed(self) -> int:
        return self.state if self.sampler_seed is None else self.sampler_seed

    @property
    def key(self) -> tuple:
        return (self.method, self.category, self.task, self.state, self.seed)


def sampler_seeds_of(state: int, count: int, fixed: int | None = None) -> list[int]:
    """The ``count`` sampler seeds of test state ``state``, or [``fixed``] (one seed given for every state)."""
    if fixed is not None:
        if count != 1:
            raise ValueError(f"one sampler seed ({fixed}) for every state cannot give {count} seeds a state")
        return [fixed]
    return [state + SAMPLER_SEED_STRIDE * r for r in range(count)]


def plan_episodes(methods, categories, tasks, states: int, sampler_seeds: int = 1,
                  fixed_seed: int | None = None) -> list[Episode]:
    """Every (method, category, task, state, sampler seed), grouped so that one graph serves a
    (category, task, method); ``sampler_seeds`` seeds a state (``sampler_seeds_of``)."""
    for method in methods:
        if method not in METHODS:
            raise ValueError(f"method {method!r} is not one of {METHODS}")
    return [Episode(m, c, t, s, seed) for c in categories for t in tasks for m in methods for s in range(states)
            for seed in sampler_seeds_of(s, sampler_seeds, fixed_seed)]


def by_graph(episodes: list[Episode]) -> dict[tuple, list[Episode]]:
    """``episodes`` by the graph that runs them, (category, task, method), in order of first appearance."""
    groups: dict[tuple, list[Episode]] = {}
    for episode in episodes:
        groups.setdefault((episode.category, episode.task, episode.method), []).append(episode)
    return groups


def share_episodes(episodes: list[Episode], workers: int) -> list[list[Episode]]:
    """``episodes`` over at most ``workers`` processes, each running a graph per (category, task,
    method) of its share. Whole groups while there are as many groups as workers; with fewer, the
    largest group is cut in halves (in order) until there are ``workers`` pieces, each then starting a
    graph of its own: seconds of start-up against the minutes of each episode, and one group
    (one category and method under ``--sampler-seeds``) no longer runs on one core of two."""
    pieces = list(by_graph(episodes).values())
    while pieces and len(pieces) < workers:
        largest = max(range(len(pieces)), key=lambda i: len(pieces[i]))
        if len(pieces[largest]) < 2:
            break
        piece = pieces.pop(largest)
        half = (len(piece) + 1) // 2
        pieces += [piece[:half], piece[half:]]
    shares: list[list[Episode]] = [[] for _ in range(workers)]
    for piece in sorted(pieces, key=len, reverse=True):
        min(shares, key=len).extend(piece)
    return [share for share in shares if share]


def row_seed(row: dict) -> int:
    """The sampler seed a results row planned with (rows from before it was recorded: the state's index)."""
    seed = row.get("sampler_seed")
    return int(row["state"]) if seed is None else int(seed)


def normalized_improvement(task: str, metric: float, c_0: float = math.nan, c_max: float = math.nan,
                           d_0: float = math.nan) -> float:
    if task == "flattening":
        return (metric - c_0) / (c_max - c_0)
    return 1.0 - metric / d_0


class ResultsStore:
    """``results.jsonl``: one line per finished episode, appended under ``flock`` and fsynced."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        rows = []
        for number, line in enumerate(self.path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a crash of another writer: only ever the last
                if number != len(self.path.read_text().splitlines()):
                    raise ValueError(f"{self.path}: line {number} is not JSON") from None
        return rows

    def done(self) -> set[tuple]:
        return {(r["method"], r["category"], r["task"], r["state"], row_seed(r)) for r in self.read()}

    def append(self, row: dict) -> None:
        line = json.dumps(row) + "\n"
        with open(self.path, "a") as out:
            fcntl.flock(out, fcntl.LOCK_EX)
            try:
                out.write(line)
                out.flush()
                os.fsync(out.fileno())
            finally:
                fcntl.flock(out, fcntl.LOCK_UN)


def summarise(rows: list[dict], actions: int) -> dict[tuple, list[tuple[float, float, int]]]:
    """(category, task, method) -> [(mean, std, count) of NI after 1 .. ``actions`` pick-and-places]."""
    groups: dict[tuple, list[list[float]]] = {}
    for row in rows:
        groups.setdefault((row["category"], row["task"], row["method"]), []).append(row["ni"])
    summary = {}
    for key, values in groups.items():
        columns = []
        for k in range(actions):
            at_k = [v[k] for v in values if len(v) > k]
            columns.append((float(np.mean(at_k)) if at_k else math.nan, float(np.std(at_k)) if at_k else math.nan,
                            len(at_k)))
        summary[key] = columns
    return summary


def _states_cell(rows: list[dict], category: str, task: str, method: str) -> str:
    """The states of one table row: their count, and the episodes where states ran under several sampler seeds."""
    keys = [(r["state"], row_seed(r)) for r in rows
            if (r["category"], r["task"], r["method"]) == (category, task, method)]
    states = len({state for state, _ in keys})
    return str(states) if len(keys) == states else f"{states} ({len(keys)} episodes)"


def _cell(mean: float, std: float) -> str:
    return "-" if math.isnan(mean) else f"{mean:.2f} ± {std:.2f}"


def table_markdown(rows: list[dict], actions: int = 3, missing: dict[tuple, str] | None = None,
                   header: str = "") -> str:
    """The paper's Table 1 layout: a block per category, a row per method, NI after 1..3 actions for
    flattening and canonicalization; the paper's value in brackets where it has one."""
    summary = summarise(rows, actions)
    categories = list(dict.fromkeys(r["category"] for r in rows)) or sorted({k[0] for k in (missing or {})})
    tasks = ("flattening", "canonicalization")
    lines = [header, "", "| category | method | " + " | ".join(
        f"{t[:5]}. {k + 1}" for t in tasks for k in range(actions)) + " | states |",
        "|---|---|" + "---|" * (2 * actions) + "---|"] if header else [
        "| category | method | " + " | ".join(f"{t[:5]}. {k + 1}" for t in tasks for k in range(actions))
        + " | states |", "|---|---|" + "---|" * (2 * actions) + "---|"]
    for category in categories:
        for method in METHODS:
            cells = []
            present = False
            for task in tasks:
                key = (category, task, method)
                reason = (missing or {}).get(key)
                for k in range(actions):
                    if key in summary:
                        present = True
                        mean, std, _ = summary[key][k]
                        ours = _cell(mean, std)
                    else:
                        ours = f"missing: {reason}" if reason and k == 0 else ("-" if not reason else "")
                        present = present or bool(reason)
                    paper = PAPER.get(key)
                    cells.append(ours + (f" [{paper[k][0]:.2f} ± {paper[k][1]:.2f}]" if paper and k < 3 else ""))
            if present:
                counts = [_states_cell(rows, category, t, method) for t in tasks]
                run = {c for c in counts if c != "0"}
                # one entry, or flattening / canonicalization where a row is still running or was cut short
                states = run.pop() if len(run) == 1 else " / ".join(counts) if run else "0"
                lines.append(f"| {category} | {METHOD_LABELS[method]} | " + " | ".join(cells) + f" | {states} |")
    return "\n".join(lines) + "\n"


STAGES = ("perception_s", "finetune_s", "rollouts_s", "scoring_s", "execution_s")


def timing_markdown(rows: list[dict], categories_for_estimate: int = 5) -> str:
    """The speed report: per category and method, the episodes run, mean seconds per episode and per
    decision stage, and what planned (dynamics model, candidates, reward); then the wall time of one
    worker per category (every method's episodes, both tasks, as many states as were run) and, from
    its mean, an estimate for ``categories_for_estimate`` categories."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["category"], row["method"]), []).append(row)
    lines = ["| category | method | episodes | s / episode | " + " | ".join(
        f"{stage[:-2]} s" for stage in STAGES) + " | planned with |", "|---|---|---|---|" + "---|" * len(STAGES)
        + "---|"]
    per_category: dict[str, float] = {}
    for (category, method) in sorted(groups, key=lambda k: (k[0], METHODS.index(k[1]) if k[1] in METHODS else 99)):
        episodes = groups[(category, method)]
        decisions = [t for r in episodes for t in r.get("timings", [])]
        seconds = [float(r.get("seconds", math.nan)) for r in episodes]
        per_category[category] = per_category.get(category, 0.0) + float(np.nansum(seconds))
        stage_means = [float(np.mean([d.get(stage, 0.0) for d in decisions])) if decisions else math.nan
                       for stage in STAGES]
        planned_with = "; ".join(sorted({r.get("planned_with") or "-" for r in episodes}))
        lines.append(f"| {category} | {METHOD_LABELS.get(method, method)} | {len(episodes)} | "
                     f"{np.nanmean(seconds):.1f} | " + " | ".join(f"{v:.2f}" for v in stage_means)
                     + f" | {planned_with} |")
    if per_category:
        lines.append("")
        lines += [f"- {category}: {total / 60:.0f} min of episodes (one worker)" for category, total in
                  per_category.items()]
        estimate = float(np.mean(list(per_category.values()))) * categories_for_estimate
        lines.append(f"- estimate for {categories_for_estimate} categories with the same methods and states: "
                     f"{estimate / 3600:.1f} h of episodes (one worker; test states and start-up not counted)")
    return "\n".join(lines) + "\n"


def plot_ni(path: str | Path, rows: list[dict], category: str, actions: int) -> None:
    """NI against the number of actions, one line per method, flattening and canonicalization side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = summarise([r for r in rows if r["category"] == category], actions)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, task in zip(axes, ("flattening", "canonicalization")):
        for method in METHODS:
            key = (category, task, method)
            if key not in summary:
                continue
            means = [m for m, _, _ in summary[key]]
            stds = [s for _, s, _ in summary[key]]
            steps = np.arange(1, actions + 1)
            ax.errorbar(steps, means, yerr=stds, marker="o", capsize=3, label=METHOD_LABELS[method])
        ax.set(title=f"{category}: {task}", xlabel="pick-and-places", ylabel="normalized improvement")
        ax.set_xticks(range(1, actions + 1))
        ax.axhline(0, color="grey", lw=0.5)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


@dataclass
class EpisodeResult:
    """One line of results.jsonl."""

    method: str
    category: str
    task: str
    state: int
    metric: list[float]  # C_t (m^2) or D_t (m) after each action
    ni: list[float]
    c_0: float | None = None
    c_max: float | None = None
    d_0: float | None = None
    outcomes: list[str] = field(default_factory=list)
    timings: list[dict] = field(default_factory=list)  # per decision: seconds of each stage
    seconds: float = 0.0
    early_stop: bool = False
    planned_with: str = ""  # the planner's dynamics model, candidates and reward, e.g. "mujoco, 40, area"
    garment_seed: int | None = None  # the test state's (test seed * 100 000 + its index); None in older rows
    sampler_seed: int | None = None  # planner_node's seed; None in older rows (the state's index)

    def to_json(self) -> dict:
        return asdict(self)

"""``medor-calibrate-xpbd``: fit the XPBD model's parameters per category to recorded simulator motion.

For each category of a medor-collect directory, the trajectories are split as the GNN's training
splits them (the first ``validation_fraction`` held out; ``--validation-fraction`` for small
collections), and a seeded random search over
``friction``, ``damping``, ``bend_compliance``, ``relaxation`` and ``iterations`` (trial 0: the
current defaults) minimises the final mean vertex error of up to ``--train-actions`` recorded
pick-and-places of the training split (``medor_dynamics.train.validation_error``: each action
rolled out from its recorded start with its recorded picker path). The best trial is then scored
on the held-out split, next to the defaults and "no motion"; unless it beats the defaults there by
``--min-gain`` (5%: smaller gains are within what a different split moves), the category keeps the
defaults (``kept_defaults: true``), so the choice rests on the held-out recordings alone, never on
evaluation states. The result is one YAML file
(written atomically), one section per category with the parameters and those three errors;
dynamics_node and the in-process planner read it through their ``xpbd_params_file`` parameter
and use a category's section for meshes of that category (the defaults for the others).

Several ``--data`` directories pool their trajectories (each directory's category split on its
own, as the GNN's training does). ``--update`` keeps the sections of categories not calibrated now
from an existing ``--out`` file, so categories recorded in different directories share one file;
each section names the directories it was fitted on (``data``).

Usage: ``medor-calibrate-xpbd --data data/collect-s0 --trials 40 --out models/xpbd_calibrated.yaml``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from medor_core.atomic import write_atomically
from medor_dynamics.xpbd import XpbdParams

#: Fitted fields and their search ranges: (low, high, "uniform" | "log" | "choice").
SEARCH_SPACE = {
    "friction": (0.0, 0.9, "uniform"),
    "damping": (0.85, 1.0, "uniform"),
    "bend_compliance": (1e-4, 3e-2, "log"),
    "relaxation": (1.0, 1.9, "uniform"),
    "iterations": ((4, 5, 6, 8), None, "choice"),
}
FITTED_FIELDS = tuple(SEARCH_SPACE)


def draw_params(rng: np.random.Generator, space: dict = SEARCH_SPACE) -> XpbdParams:
    """XpbdParams with the fields of ``space`` (shaped as SEARCH_SPACE) drawn at random, the rest defaults."""
    values = {}
    for name, (low, high, kind) in space.items():
        if kind == "uniform":
            values[name] = float(rng.uniform(low, high))
        elif kind == "log":
            values[name] = float(np.exp(rng.uniform(np.log(low), np.log(high))))
        else:
            values[name] = int(rng.choice(low))
    return dataclasses.replace(XpbdParams(), **values)


def load_calibration(path: str | Path) -> dict[str, XpbdParams]:
    """{category: XpbdParams} of a ``medor-calibrate-xpbd`` file; a bad file or field raises
    ValueError naming both."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ValueError(f"xpbd_params_file {path}: cannot read it: {error}") from None
    if not isinstance(document, dict) or not isinstance(document.get("categories"), dict):
        raise ValueError(f"xpbd_params_file {path}: field 'categories' (a mapping) is missing")
    defaults = XpbdParams()
    known = [f.name for f in dataclasses.fields(XpbdParams)]
    table = {}
    for category, section in document["categories"].items():
        params = (section or {}).get("params")
        if not isinstance(params, dict):
            raise ValueError(f"xpbd_params_file {path}: field 'categories.{category}.params' is missing")
        for name, value in params.items():
            if name not in known:
                raise ValueError(f"xpbd_params_file {path}: field 'categories.{category}.params.{name}' is not an "
                                 f"XPBD parameter ({', '.join(known)})")
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value) or value < 0:
                raise ValueError(f"xpbd_params_file {path}: field 'categories.{category}.params.{name}' must be a "
                                 f"non-negative number, got {value!r}")
        # each value as the type of its default (iterations and substeps are counts)
        table[category] = dataclasses.replace(defaults, **{name: type(getattr(defaults, name))(value)
                                                           for name, value in params.items()})
    return table


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from medor_dynamics.train import TrainConfig, load_records, split_records, validation_error
    from medor_dynamics.xpbd import XpbdModel

    parser = argparse.ArgumentParser(prog="medor-calibrate-xpbd", description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, nargs="+", help="medor-collect directories")
    parser.add_argument("--out", required=True, help="the YAML file to write")
    parser.add_argument("--update", action="store_true",
                        help="keep the other categories' sections of an existing --out file")
    parser.add_argument("--trials", type=int, default=40, help="random-search trials per category (trial 0: defaults)")
    parser.add_argument("--train-actions", type=int, default=60, help="training pick-and-places scored per trial")
    parser.add_argument("--categories", nargs="*", help="default: every category in the data")
    parser.add_argument("--min-gain", type=float, default=0.05,
                        help="keep the defaults unless the best trial's held-out error is this share lower")
    parser.add_argument("--validation-fraction", type=float, default=TrainConfig.validation_fraction,
                        help="share of each category's trajectories held out (first ones; at least one); the "
                        "default is medor-train-dynamics'")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--torch-threads", type=int, default=1)
    args = parser.parse_args(argv)
    if not 0.0 < args.validation_fraction < 1.0:
        parser.error(f"--validation-fraction: {args.validation_fraction} is not in (0, 1)")
    torch.set_num_threads(args.torch_threads)
    # held out per category of each directory, as medor-train-dynamics holds out
    held_out_all, training_all = split_records(load_records(args.data), args.validation_fraction)
    present = sorted({record.category for record in training_all})
    categories = args.categories or present
    missing = [c for c in categories if c not in present]
    if missing:
        parser.error(f"--categories: {missing} have no trajectories in {args.data} (it has {present})")
    document = {"data": list(args.data), "trials": args.trials, "train_actions": args.train_actions,
                "min_gain": args.min_gain, "seed": args.seed, "categories": {}}
    if args.update and Path(args.out).exists():
        load_calibration(args.out)  # a broken file fails here, naming the field, before any work
        previous = yaml.safe_load(Path(args.out).read_text())
        earlier = previous.get("data", [])
        earlier = [earlier] if isinstance(earlier, str) else list(earlier)
        for category, section in previous["categories"].items():
            if category not in categories:
                document["categories"][category] = {**section, "data": list(section.get("data", earlier))}
        document["data"] = list(dict.fromkeys(earlier + list(args.data)))
    for category in categories:
        held_out = [record for record in held_out_all if record.category == category]
        training = [record for record in training_all if record.category == category]
        rng = np.random.default_rng([args.seed, len(category)])
        subset = _action_subset(training, args.train_actions, rng)
        trials = [XpbdParams()] + [draw_params(rng) for _ in range(args.trials - 1)]
        errors = []
        start = time.perf_counter()
        for params in tqdm(trials, desc=f"{category}: XPBD trials", unit="trial"):
            errors.append(validation_error(XpbdModel(params), subset)[0])
        best = trials[int(np.argmin(errors))]
        calibrated, still = validation_error(XpbdModel(best), held_out)
        default, _ = validation_error(XpbdModel(), held_out)
        kept_defaults = calibrated > (1.0 - args.min_gain) * default
        chosen = XpbdParams() if kept_defaults else best
        actions = sum(len(r.actions) for r in held_out)
        document["categories"][category] = {
            "data": list(args.data), "trials": args.trials, "train_actions": sum(len(r.actions) for r in subset),
            "params": {name: getattr(chosen, name) for name in FITTED_FIELDS},
            "kept_defaults": bool(kept_defaults),
            "best_trial_params": {name: getattr(best, name) for name in FITTED_FIELDS},
            "held_out_error_mm": round(1000 * calibrated, 1), "defaults_held_out_error_mm": round(1000 * default, 1),
            "no_motion_held_out_mm": round(1000 * still, 1), "held_out_actions": actions,
            "held_out_trajectories": len(held_out),
            "train_error_mm": round(1000 * min(errors), 1), "defaults_train_error_mm": round(1000 * errors[0], 1),
            "search_s": round(time.perf_counter() - start, 1)}
        print(f"{category}: held-out final mean vertex error {1000 * calibrated:.1f} mm best trial, "
              f"{1000 * default:.1f} mm defaults, {1000 * still:.1f} mm no motion ({actions} actions): "
              + ("defaults kept (gain below --min-gain)" if kept_defaults else
                 f"params {document['categories'][category]['params']}"), flush=True)
        write_atomically(Path(args.out), "# medor-calibrate-xpbd output: XPBD parameters per category, fitted to "
                          "recorded simulator motion\n" + yaml.safe_dump(document, sort_keys=False))
    return 0


def _action_subset(records: list, count: int, rng: np.random.Generator) -> list:
    """Records holding ``count`` actions drawn without replacement from ``records`` (all when fewer)."""
    from medor_dynamics.train import MeshRecord

    pairs = [(r, a) for r in records for a in r.actions]
    chosen = rng.choice(len(pairs), size=min(count, len(pairs)), replace=False)
    return [MeshRecord(pairs[i][0].faces, pairs[i][0].rest, [pairs[i][1]]) for i in sorted(chosen)]


if __name__ == "__main__":
    raise SystemExit(main())

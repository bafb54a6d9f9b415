"""medor-compare: pairing two runs state by state, the paired statistics, and the command's errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from medor_bringup.compare import compare, comparison_markdown, main, pair_rows, seed_rounds


def _row(method, state, ni, category="Skirt", task="flattening", c_0=0.03, c_max=0.07):
    return {"method": method, "category": category, "task": task, "state": state, "ni": list(ni),
            "c_0": c_0 + state * 1e-3, "c_max": c_max, "d_0": None}


def _write_run(folder, rows):
    folder.mkdir(parents=True)
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def test_pairs_match_states_and_the_statistics_are_those_of_the_differences():
    a = [_row("oracle", s, ni) for s, ni in enumerate([(0.2, 0.5, 1.2), (0.1, 0.3, 0.6), (0.0, 0.2, 0.4)])]
    b = [_row("oracle", s, ni) for s, ni in enumerate([(0.1, 0.4, 0.9), (0.3, 0.4, 0.7), (0.0, 0.1, 0.1)])]
    b.append(_row("oracle", 7, (0.5, 0.5, 0.5)))  # B only: not paired
    pairs = pair_rows(a, b, "oracle", "oracle")
    assert [p.label for p in pairs] == ["A state 0", "A state 1", "A state 2"]
    (result,) = compare(pairs, resamples=999)
    assert result.states == 3 and (result.category, result.task) == ("Skirt", "flattening")
    np.testing.assert_allclose(result.mean_a, [0.1, 1.0 / 3, 2.2 / 3])
    np.testing.assert_allclose(result.difference, [-1 / 30, 0.1 / 3, 0.5 / 3])
    assert (result.low <= result.difference).all() and (result.difference <= result.high).all()
    np.testing.assert_array_equal(result.wins_a, [1, 2, 2])  # after 1 one tie
    np.testing.assert_array_equal(result.wins_b, [1, 1, 1])
    # capped at 1: state 0's 1.2 against 0.9 counts as 1.0 against 0.9
    assert result.capped_difference[-1] == pytest.approx((0.1 - 0.1 + 0.3) / 3)
    np.testing.assert_allclose(result.capped_difference[:2], result.difference[:2])
    assert (0 < result.wilcoxon_p).all() and (result.wilcoxon_p <= 1).all()
    table = comparison_markdown([result], "mujoco", "xpbd")
    assert "| Skirt | flattening | 3 | 1 | 0.10 | 0.13 | -0.03 [" in table
    assert "| Skirt | flattening | 3 | 3 | 0.73 | 0.57 | +0.17 [" in table and "| 2 / 1 |" in table


def test_a_method_against_another_of_the_same_run():
    rows = [_row("oracle", 0, (0.5,)), _row("oracle", 1, (0.7,)), _row("random", 0, (0.1,)), _row("random", 1, (0.2,))]
    (result,) = compare(pair_rows(rows, rows, "oracle", "random"))
    np.testing.assert_allclose(result.difference, [0.45])
    assert (result.wins_a[0], result.wins_b[0]) == (2, 0)


def test_one_state_has_no_interval_and_equal_runs_no_p_value():
    (one,) = compare(pair_rows([_row("oracle", 0, (0.5,))], [_row("oracle", 0, (0.2,))], "oracle", "oracle"))
    assert math.isnan(one.low[0]) and math.isnan(one.wilcoxon_p[0])
    rows = [_row("oracle", s, (0.4,)) for s in range(3)]
    (same,) = compare(pair_rows(rows, rows, "oracle", "oracle"))
    assert same.difference[0] == 0 and same.low[0] == same.high[0] == 0 and math.isnan(same.wilcoxon_p[0])


def test_runs_on_different_test_states_are_refused_naming_the_state():
    a = [_row("oracle", 0, (0.5,)), _row("oracle", 1, (0.5,))]
    b = [_row("oracle", 0, (0.5,)), _row("oracle", 1, (0.5,), c_max=0.08)]
    with pytest.raises(ValueError, match="Skirt flattening state 1: A and B start from different test states"):
        pair_rows(a, b, "oracle", "oracle")
    with pytest.raises(ValueError, match="share no finished episode"):
        pair_rows(a, b, "oracle", "random")


def test_the_command_pools_run_pairs_and_writes_the_table_and_plot(tmp_path, capsys):
    seed_1 = [_row("oracle", s, (0.3, 0.6)) for s in range(2)]
    seed_2 = [_row("oracle", s, (0.2, 0.4), c_0=0.02) for s in range(2)]
    a1 = _write_run(tmp_path / "a1", seed_1)
    a2 = _write_run(tmp_path / "a2", seed_2)
    b1 = _write_run(tmp_path / "b1", [dict(r, ni=[0.1, 0.2]) for r in seed_1])
    b2 = _write_run(tmp_path / "b2", [dict(r, ni=[0.1, 0.5]) for r in seed_2])
    out = tmp_path / "cmp"
    assert main(["--a", str(a1), str(a2), "--b", str(b1), str(b2), "--labels", "new", "old", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| Skirt | flattening | 4 | 1 | 0.25 | 0.10 | +0.15 [+0.10, +0.20] |" in printed
    assert "| Skirt | flattening | 4 | 2 | 0.50 | 0.35 | +0.15 [-0.10, +0.40] |" in printed
    written = (out / "compare.md").read_text()
    assert written.startswith(printed)  # then every state's rows, named by run and state
    assert f"| Skirt | flattening | {a2} state 1 | 0.20 / 0.40 | 0.10 / 0.50 | -0.10 |" in written
    assert written.count("| Skirt | flattening | ") == 2 + 4
    assert (out / "compare_skirt_flattening.png").stat().st_size > 0


def test_the_command_fails_clearly(tmp_path, capsys):
    run = _write_run(tmp_path / "run", [_row("oracle", 0, (0.3,))])
    assert main(["--a", str(run), "--b", str(tmp_path / "missing")]) == 2
    assert "missing/results.jsonl: no such file" in capsys.readouterr().err
    assert main(["--a", str(run), "--b", str(run), "--categories", "Dress"]) == 2
    assert "no paired state" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--a", str(run), str(run), "--b", str(run)])
    assert "give them in pairs" in capsys.readouterr().err


def test_pairing_by_index_takes_states_of_other_starts_and_says_so(tmp_path, capsys):
    springs = _write_run(tmp_path / "springs", [_row("oracle", s, (0.2, 0.3)) for s in range(2)])
    denim = _write_run(tmp_path / "denim", [_row("oracle", s, (0.4, 0.5), c_0=0.04, c_max=0.075) for s in range(2)])
    assert main(["--a", str(denim), "--b", str(springs)]) == 2  # other starts: refused without the flag
    assert "start from different test states" in capsys.readouterr().err
    assert main(["--a", str(denim), "--b", str(springs), "--pair-by-index"]) == 0
    printed = capsys.readouterr().out
    assert "States paired by index alone" in printed
    assert "| Skirt | flattening | 2 | 2 | 0.50 | 0.30 | +0.20 [+0.20, +0.20] |" in printed


def test_pairing_by_index_refuses_states_of_other_garments():
    """Sets whose making passed over other indices (rows record their garment seeds) are not paired."""
    a = [dict(_row("oracle", s, (0.2,)), garment_seed=8_400_000 + g) for s, g in enumerate((0, 1))]
    b = [dict(_row("oracle", s, (0.3,)), garment_seed=8_400_000 + g) for s, g in enumerate((0, 2))]
    with pytest.raises(ValueError, match=r"state 1: A and B planned different garments \(garment seeds 8400001 "
                                         r"and 8400002\)"):
        pair_rows(a, b, "oracle", "oracle", same_start=False)
    older = [_row("oracle", s, (0.3,)) for s in range(2)]  # rows before garment seeds were recorded
    assert len(pair_rows(a, older, "oracle", "oracle", same_start=False)) == 2


def _seeded(method, state, seed, ni, garment=8_700_000):
    return dict(_row(method, state, ni), sampler_seed=seed, garment_seed=garment + state)


def test_sampler_seeds_pair_by_seed_and_count_a_state_once():
    """Rows of medor-eval --sampler-seeds: a pair per (state, seed), a state's pairs averaged before
    the statistics (its seeds are not independent states)."""
    a = [_seeded("oracle", 0, 0, (0.2,)), _seeded("oracle", 0, 1000, (0.6,)),
         _seeded("oracle", 1, 1, (0.5,)), _seeded("oracle", 1, 1001, (0.3,))]
    b = [_seeded("oracle", 0, 1000, (0.2,)), _seeded("oracle", 0, 0, (0.4,)),  # another order
         _seeded("oracle", 1, 1, (0.1,)), _seeded("oracle", 1, 2001, (0.9,))]  # 2001: A has no such episode
    pairs = pair_rows(a, b, "oracle", "oracle")
    assert [p.label for p in pairs] == ["A state 0", "A state 0, seed 1000", "A state 1"]
    np.testing.assert_allclose([p.ni_b[0] for p in pairs], [0.4, 0.2, 0.1])  # matched by seed, not by order
    (result,) = compare(pairs, resamples=999)
    assert (result.states, result.pairs) == (2, 3)
    # state 0: A (0.2 + 0.6) / 2 = 0.4 against (0.4 + 0.2) / 2 = 0.3; state 1: 0.5 against 0.1
    np.testing.assert_allclose(result.mean_a, [0.45])
    np.testing.assert_allclose(result.difference, [0.25])
    assert (result.wins_a[0], result.wins_b[0]) == (2, 0)
    assert "| Skirt | flattening | 2 (3 pairs) | 1 | 0.45 | 0.20 | +0.25 [+0.10, +0.40] |" in \
        comparison_markdown([result], "new", "old")
    # by seed round: the first seed of each state, then the second (state 1 has none)
    rounds = seed_rounds(pairs)
    assert [[p.label for p in r] for r in rounds] == [["A state 0", "A state 1"], ["A state 0, seed 1000"]]
    assert seed_rounds(pairs[:1]) == [pairs[:1]] and seed_rounds([]) == []


def test_run_pairs_of_other_seeds_on_the_same_states_average_per_garment(tmp_path, capsys):
    """One run pair per --planner-param seed:=S on the same test states: a state's pairs from both
    folder pairs are one state (told apart by garment seed)."""
    runs = {}
    for name, nis in (("a0", (0.2, 0.5)), ("a1", (0.6, 0.5)), ("b0", (0.4, 0.1)), ("b1", (0.2, 0.1))):
        runs[name] = _write_run(tmp_path / name, [dict(_row("oracle", s, (ni,)), garment_seed=8_700_000 + s)
                                                  for s, ni in enumerate(nis)])
    assert main(["--a", str(runs["a0"]), str(runs["a1"]), "--b", str(runs["b0"]), str(runs["b1"]),
                 "--out", str(tmp_path / "cmp")]) == 0
    printed = capsys.readouterr().out
    assert "| Skirt | flattening | 2 (4 pairs) | 1 | 0.45 | 0.20 | +0.25 [+0.10, +0.40] |" in printed
    # each run pair is a seed round: round 1 alone differs by -0.2 and +0.4, round 2 by +0.4 and +0.4
    assert "| Skirt | flattening | 1 | 2 | 0.35 | 0.25 | +0.10 [-0.20, +0.40] | 1 / 1 |" in printed
    assert "| Skirt | flattening | 2 | 2 | 0.55 | 0.15 | +0.40 [+0.40, +0.40] | 2 / 0 |" in printed
    written = (tmp_path / "cmp" / "compare.md").read_text()
    assert written.count("| Skirt | flattening | ") == 1 + 2 + 4  # the table, the rounds, every pair
    assert (tmp_path / "cmp" / "compare_skirt_flattening_rounds.png").stat().st_size > 0

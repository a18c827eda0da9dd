"""The study's result cells: written atomically beside their setting, read back, pooled over seeds with
the Wilson interval (hand-worked numbers, z = 1.959964)."""

from __future__ import annotations

import json

import pytest

from lerobot_emma.study.cli import parse_args
from lerobot_emma.study.results import pooled, read_cells, setting_id, wilson, write_cell


def test_wilson_intervals_worked_by_hand():
    # p = k/n, d = 1 + z²/n, centre = (p + z²/2n) / d, half = z sqrt(p(1-p)/n + z²/4n²) / d; z² = 3.841459
    assert wilson(12, 24) == pytest.approx((0.314274, 0.685726), abs=1e-5)  # centre 0.5, half 0.185726
    assert wilson(0, 24) == pytest.approx((0.0, 0.137976), abs=1e-5)  # upper = z² / (n + z²)
    assert wilson(0, 24)[0] == 0.0 and wilson(24, 24)[1] == 1.0  # exactly: a chart's whisker is >= 0
    assert wilson(24, 24) == pytest.approx((0.862024, 1.0), abs=1e-5)
    # 65/72: p 0.902778, d 1.053354, centre 0.929455 / d = 0.882377, half 0.073448 / d = 0.069728
    assert wilson(65, 72) == pytest.approx((0.812649, 0.952105), abs=1e-5)
    with pytest.raises(ValueError, match="needs trials"):
        wilson(0, 0)


def _cell(variant: str, seed: int | None, wins: int, n: int = 24) -> dict:
    successes = {str(layout): layout < wins for layout in range(n)}
    return {"variant": variant, "seed": seed, "rows": [{"variant": variant, "seed": seed, "layouts": "train",
                                                        "successes": successes}]}  # fmt: skip


def test_cells_are_read_back_and_pooled_over_seeds(tmp_path):
    args = parse_args(["--seeds=1000,2000,3000"])
    folder = tmp_path / setting_id(args)
    for cell in (_cell("expert", None, 24), _cell("emma_x", 2000, 21), _cell("emma_x", 1000, 24)):
        write_cell(folder, cell, args)
    write_cell(folder, _cell("emma_x", 3000, 20), args)
    assert sorted(p.name for p in folder.iterdir()) == [
        "emma_x_seed1000.json", "emma_x_seed2000.json", "emma_x_seed3000.json", "expert.json", "setting.json",
    ]  # fmt: skip
    written = json.loads((folder / "emma_x_seed3000.json").read_text())
    assert written["command"].startswith("emma-sim-study") and written["commit"]
    (folder / "emma_x_seed3000.json").write_text(json.dumps({**written, "commit": "abc1234"}))
    write_cell(folder, _cell("emma_x", 3000, 20), args)  # a rerun from the cached stages: nothing new
    assert json.loads((folder / "emma_x_seed3000.json").read_text())["commit"] == "abc1234"
    write_cell(folder, _cell("emma_x", 3000, 19), args)  # measured again, differently: replaced
    assert json.loads((folder / "emma_x_seed3000.json").read_text())["commit"] != "abc1234"
    write_cell(folder, _cell("emma_x", 3000, 20), args)
    assert json.loads((folder / "setting.json").read_text())["setting"]["task"] == "put_carrot_on_plate"

    summary = {row["variant"]: row for row in pooled(read_cells(folder, args))}
    emma = summary["emma_x"]
    assert [(run["seed"], run["wins"]) for run in emma["runs"]] == [(1000, 24), (2000, 21), (3000, 20)]
    assert emma["pooled"] == (65, 72) and emma["range"] == (20, 24)
    assert emma["mean"] == pytest.approx((24 + 21 + 20) / 72)
    assert emma["interval"] == pytest.approx((0.812649, 0.952105), abs=1e-5)
    assert summary["expert"]["pooled"] == (24, 24) and summary["expert"]["runs"][0]["seed"] is None


def test_the_setting_ignores_seeds_and_variants_but_not_what_decides_a_result():
    base = setting_id(parse_args([]))
    assert setting_id(parse_args(["--seeds=2000", "--ecot", "--variants=emma_x", "--out=elsewhere"])) == base
    assert setting_id(parse_args(["--steps=3000"])) != base
    assert setting_id(parse_args(["--train-layouts=0-3,6-9", "--eval-layouts=4,5"])) != base


def test_a_cell_of_another_setting_is_left_out_and_named(tmp_path, capsys):
    write_cell(tmp_path, _cell("emma_x", 1000, 24), parse_args(["--steps=3000"]))  # as if the default changed
    assert read_cells(tmp_path, parse_args([])) == []
    assert "emma_x_seed1000.json left out: made with {'steps': 3000}" in capsys.readouterr().out


def test_a_broken_cell_names_its_file(tmp_path):
    (tmp_path / "emma_x_seed1000.json").write_text("{not json")
    with pytest.raises(SystemExit, match=r"emma_x_seed1000\.json is not JSON"):
        read_cells(tmp_path, parse_args([]))

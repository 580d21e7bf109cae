"""The collision census benchmark's pure helpers (the experiments themselves run in benchmarks/, minutes each)."""

import json

import numpy as np
import pytest

from benchmarks.collision_census import census_table, frozen_cause, stage_severity, stop_arcs
from sb3_usdc.safety.ladder import STAGES


class Route:
    box_entry, box_exit = 40.0, 50.0


def test_stop_arcs_run_from_the_front_at_the_stop_line_to_the_rear_at_the_box_exit():
    np.testing.assert_allclose(stop_arcs(Route(), 5.0, 2.0), [37.5, 39.5, 41.5, 43.5, 45.5, 47.5, 49.5, 51.5])
    np.testing.assert_allclose(stop_arcs(Route(), 5.0, 5.0, start=30.0), [30.0, 35.0, 40.0, 45.0, 50.0])


def test_stage_severity_ranks_repeated_linearisations_as_their_stage():
    assert [stage_severity(stage) for stage in STAGES] == list(range(len(STAGES)))
    assert stage_severity("hard@2") == stage_severity("hard") < stage_severity("soft")
    assert stage_severity("unknown") == len(STAGES)


def test_frozen_cause_tells_the_filter_holding_from_the_model_waiting_and_where():
    held = [("cbf", 0.8, -1.0, 0.0)] * 3 + [("rl", -0.5, -0.5, 0.0)] * 3  # half the waiting: the filter brakes u_RL
    assert frozen_cause(-3.0, 5.0, held) == "filter holds | before the box"  # front 0.5 m before the stop line
    assert frozen_cause(-2.0, 5.0, held) == "filter holds | in the box"
    assert frozen_cause(4.0, 5.0, held[1:]) == "model waits | in the box"  # held 2 of 5 waiting steps
    assert frozen_cause(30.0, 5.0, held + [("rl", 0.5, 0.5, 8.0)] * 20) == "filter holds | late"  # driving steps: no waiting
    within_margin = [("cbf-unsafe", 0.0, -0.02, 0.0)] * 4
    assert frozen_cause(-9.0, 5.0, within_margin) == "model waits | before the box"
    assert frozen_cause(-9.0, 5.0, [("rl-unsafe", 1.0, 1.0, 0.5)] * 4) == "model waits | before the box"
    assert frozen_cause(-9.0, 5.0, []) == "model waits | before the box"


def test_census_table_puts_columns_side_by_side(tmp_path):
    def write(name, task, sr, fr, cr, causes):
        path = tmp_path / name
        path.write_text(json.dumps({task: {"SR": sr, "FR": fr, "CR": cr, "causes": causes}, "command": "x"}))
        return str(path)

    before = [write("l.json", "left", 0.8, 0.15, 0.05, {"ego into vehicle": 2, "ego into vehicle | last stage none": 2})]
    before.append(write("s.json", "straight", 1.0, 0.0, 0.0, {}))
    after = [write("a.json", "left", 0.9, 0.1, 0.0, {})]
    lines = census_table({"model usdc": {"before": before, "after": after}}).splitlines()
    assert lines[0].startswith("| driver | task | before SR / FR / CR (%) | after SR / FR / CR (%) |")
    assert lines[2] == "| model usdc | left | 80.0 / 15.0 / 5.0 | 90.0 / 10.0 / 0.0 | ego into vehicle 2 | none |"
    assert lines[3] == "| model usdc | straight | 100.0 / 0.0 / 0.0 |  | none |  |"
    assert len(lines) == 4  # no right-turn results: no row
    with pytest.raises(FileNotFoundError):
        census_table({"expert": {"now": [str(tmp_path / "missing.json")]}})

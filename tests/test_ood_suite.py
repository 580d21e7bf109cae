"""The out-of-distribution suite (benchmarks/ood_suite.py): AUROC by hand, the shifts' environments, the noise."""

import numpy as np
import pytest

from benchmarks.ood_suite import SHIFTS, auroc, make_env, summarise


def test_auroc_by_hand():
    assert auroc([0.0, 1.0], [2.0, 3.0]) == 1.0
    assert auroc([2.0, 3.0], [0.0, 1.0]) == 0.0
    assert auroc([1.0, 1.0], [1.0, 1.0]) == 0.5  # ties count half
    # 3 of the 4 pairs have the shifted value larger, one is tied: (3 + 0.5) / 4
    assert auroc([0.0, 1.0], [1.0, 2.0]) == pytest.approx((3 + 0.5) / 4)


@pytest.mark.parametrize(("shift", "size"), [(shift, k) for shift, sizes in SHIFTS.items() for k in range(len(sizes))])
def test_every_shift_makes_a_valid_environment(shift, size):
    _, config, noise = SHIFTS[shift][size]
    env = make_env("left", config, noise)
    obs, _ = env.reset(seed=1)
    obs, *_ = env.step(np.zeros(2))
    assert env.observation_space.contains(obs)
    base = env.unwrapped
    if "vehicle_speed_range" in config:
        assert base.config["vehicle_speed_range"] == config["vehicle_speed_range"]
    if "other_vehicles_type" in config:
        assert all(v.LENGTH > base.vehicle.LENGTH for v in base.road.vehicles if v is not base.vehicle)
    env.close()


def test_observation_noise_is_seeded_and_shifts_the_observation():
    clean = make_env("left", {}, 0.0).reset(seed=3)[0]
    first = make_env("left", {}, 0.1).reset(seed=3)[0]
    again = make_env("left", {}, 0.1).reset(seed=3)[0]
    np.testing.assert_array_equal(first, again)
    assert 0.05 < np.std(first - clean) < 0.15


def test_summarise_scores_a_shift_that_raises_sigma():
    rng = np.random.default_rng(0)
    reference = [{"outcome": "success", **{n: rng.uniform(0, 1, 20) for n in ("sigma_eu", "sigma_au", "sigma_ju")}}]
    shifted = [{"outcome": "collision", **{n: rng.uniform(1, 2, 20) for n in ("sigma_eu", "sigma_au", "sigma_ju")}}]
    row = summarise(reference, shifted)
    assert row["sigma_eu_auroc_step"] == 1.0 and row["collision"] == 1.0 and row["sigma_eu_ratio"] > 2.0

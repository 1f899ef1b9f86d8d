"""Golden scenarios of the paper on the 4x4-box field (10 m x 2 m boxes, 1 m gaps), 3 UGVs
from nodes 0, 24, 56, Gaussian phi. Numbers pinned from the literal rule (paper mode) and
from the greedy rule (``mode = "greedy"``, the complete mode before route plans); see README
"Planner modes". Mode ``complete`` (routes) is pinned by what it must achieve, not by a walk:
OR-tools results depend on the solver's search, so they are run with a solution limit."""

import numpy as np
import pytest

from planner.field import grid_field
from planner.model import Params
from planner.oracle import oracle_step
from planner.scenario import load_scenario, resolve
from planner.simulate import lawnmower, simulate

F = grid_field(4, 4, 10, 2, 1)
STARTS = [0, 24, 56]
SCENARIOS = ["none", "regular", "headon", "sudden", "mud"]


def run(name, mode, **kw):
    if mode == "complete":
        kw.setdefault("route_solution_limit", 30)
    return simulate(F, resolve(load_scenario(name), F), Params(mode=mode), STARTS,
                    max_steps=400, **kw)


def test_paper_first_H_and_stall_in_none():
    r = run("none", "paper")
    assert round(r.H[0], 2) == 473.44
    assert r.reason == "stalled"
    assert round(r.covered_fraction * 64) == 25


def test_paper_moving_obstacle_changes_neither_first_H_nor_first_moves():
    none, reg = run("none", "paper"), run("regular", "paper")
    assert round(reg.H[0], 2) == round(none.H[0], 2) == 473.44
    # the literal rule scores a candidate by J from it, which never includes the edge being
    # driven: the moves before the machine comes near are those of the empty field
    assert reg.positions[:4] == none.positions[:4]


@pytest.mark.parametrize("name", SCENARIOS)
def test_paper_mode_stalls_before_full_coverage(name):
    r = run(name, "paper")
    assert r.covered_fraction < 1.0
    assert r.reason in ("stalled", "max_steps")


@pytest.mark.parametrize("mode", ["greedy", "complete"])
@pytest.mark.parametrize("name", SCENARIOS)
def test_completing_modes_cover_everything_safely(name, mode):
    r = run(name, mode)
    assert r.reason == "covered" and r.covered_fraction == 1.0
    for step in r.positions:
        assert len(set(step)) == len(step), "two UGVs on one node"
    if r.min_detected_obstacle_distance_m is not None:
        assert r.min_detected_obstacle_distance_m >= 1.0 - 1e-6
    if name in ("regular", "headon"):          # seen from the start: never within 1 m
        assert r.min_obstacle_distance_m >= 1.0 - 1e-6
        assert r.obstacle_conflicts == 0


def test_greedy_none_matches_the_measured_walk():
    r = run("none", "greedy")
    assert r.steps == 41 and r.distance_m["total"] == pytest.approx(352.0)


def test_complete_none_drives_half_the_greedy_walk_and_is_reproducible():
    a, b = run("none", "complete"), run("none", "complete")
    assert a.positions == b.positions                       # solution limit: same routes
    assert a.reason == "covered" and a.distance_m["total"] <= 0.6 * 352.0
    assert a.steps < 41 and a.replans == 1
    assert set(a.reasons[0]) == {"route"}


@pytest.mark.parametrize("name", ["regular", "headon", "sudden", "mud"])
def test_complete_dynamic_costs_at_most_1_3x_its_static_plan(name):
    static = run("none", "complete").distance_m["total"]
    assert run(name, "complete").distance_m["total"] <= 1.3 * static


def test_lawnmower_meets_the_machine_the_adaptive_planner_avoids():
    for name in ("regular", "headon"):
        sc = resolve(load_scenario(name), F)
        lm = lawnmower(F, sc, STARTS)
        assert lm.covered_fraction == 1.0
        assert lm.min_obstacle_distance_m < 1.0 and lm.obstacle_conflicts > 0
        for mode in ("greedy", "complete"):
            ad = run(name, mode)
            assert ad.min_obstacle_distance_m >= 1.0 - 1e-6


def test_oracle_reproduces_the_paper_stall():
    sc = resolve(load_scenario("none"), F)
    r = simulate(F, sc, Params(mode="paper"), STARTS, max_steps=60,
                 step_fn=lambda f, w, phi, s, p: oracle_step(f, w, phi, s, p))
    assert round(r.H[0], 2) == 473.44 and round(r.covered_fraction * 64) == 25


def test_mud_makes_paths_avoid_the_patch():
    none, mud = run("none", "greedy"), run("mud", "greedy")
    sc = resolve(load_scenario("mud"), F)
    from planner.weights import mud_penalty

    pen = mud_penalty(F, sc.mud, Params())
    def mud_edges(r):
        n = 0
        for a, b in zip(r.positions, r.positions[1:], strict=False):
            for u, v in zip(a, b, strict=True):
                if u != v and pen[F.edge_index(u, v)] > 0:
                    n += 1
        return n
    assert mud_edges(mud) < mud_edges(none)
    assert np.sum(mud.H) > np.sum(none.H)

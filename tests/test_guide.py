"""NN guidance: the network, snapping, expert data, project, lift, the loop, determinism, margin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nnsynth_spec import Diagnostic, load_model, model_from_text, spec_from_text
from nnsynth_spec.guide import guided_synthesis, load_expert, snap
from nnsynth_spec.margin import margin

from .conftest import MODELS
from .test_cost import PLANE, PLANE_SPEC

LINE = """model line
state x in [0, 4] step 1
input u in [-1, 1] step 0.5
dynamics { x' = x + u }
noise gaussian std 0.5
"""


def test_snap_to_the_nearest_grid_point():
    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    u = np.array([[-1.0, -1.0], [0.04, 0.06], [1.5, 0.96]])
    idx = snap(m, u)
    assert np.stack(np.unravel_index(idx, m.input_counts), 1).tolist() == [[0, 0], [10, 11], [20, 20]]


@pytest.mark.parametrize("system, trajectories", [("robot2d", 121), ("room5d", 935), ("traffic5d", 500)])
def test_shipped_expert_data(system, trajectories):
    m = load_model(MODELS / system / f"{system}.nnm")
    data = load_expert(m.guide_settings["expert"], m)
    assert data.trajectories == trajectories
    lo = np.array([u.lo for u in m.inputs]) - 1e-9
    hi = np.array([u.hi for u in m.inputs]) + 1e-9
    assert np.all((data.u >= lo) & (data.u <= hi))


def test_bad_expert_file_is_a_diagnostic(tmp_path):
    m = model_from_text(LINE)
    path = tmp_path / "e.csv"
    path.write_text("traj,t,x\n0,0,1\n")
    with pytest.raises(Diagnostic, match="lacks the columns u"):
        load_expert(path, m)
    path.write_text("traj,t,x,u\n0,0,1,abc\n")
    with pytest.raises(Diagnostic, match="line 2: a value that is not a number"):
        load_expert(path, m)


def test_same_seed_gives_the_same_controller():
    m = model_from_text(LINE)
    s = spec_from_text("region goal = x in [3, 4]\nrequire F[0,3] goal\nprobability >= 0.5\n", m)
    runs = [guided_synthesis(m, s, local_actions=2, iterations=2, epochs=5, lift_epochs=5, seed=7) for _ in range(2)]
    assert all(np.array_equal(a, b) for a, b in zip(runs[0].result.controller, runs[1].result.controller))
    assert runs[0].bootstrap is not None and "coarsened 1x" in runs[0].bootstrap
    assert [r.v_avg for r in runs[0].rounds] == [r.v_avg for r in runs[1].rounds]


def test_robot_margin_by_hand():
    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    mg = margin(m, 16)
    lam, area = math.sqrt(0.5 ** 2 * 2), 400.0
    l_tau = 1.0 * math.exp(-0.5) / (0.75 * (2 * math.pi) * 0.75 ** 2)  # L_f = 1: the Jacobian is I
    assert mg.cell_diameter == pytest.approx(lam) and mg.measure == area
    assert mg.lipschitz_f == pytest.approx(1.0, rel=1e-9)
    assert mg.value == pytest.approx(lam * 16 * area * l_tau, rel=1e-9)
    assert mg.vacuous and mg.value == pytest.approx(1035.5, abs=0.1)


def test_room_margin_by_hand():
    m = load_model(MODELS / "room5d" / "room5d.nnm")
    mg = margin(m, 8)
    eta, beta = 0.3, 0.022
    # |J| is bounded entrywise by the circulant matrix with diagonal 1 - 2 eta - beta (+ gamma u in
    # rooms 1, 3, whose bound over u in [0, 1] is 1 - 2 eta - beta) and eta off-diagonal; its spectral
    # norm is the row sum
    diag = 1 - 2 * eta - beta
    assert mg.lipschitz_f == pytest.approx(diag + 2 * eta, rel=1e-9)
    assert mg.cell_diameter == pytest.approx(math.sqrt(5 * 0.4 ** 2))
    assert mg.measure == pytest.approx(2.4 ** 5)


def test_project_windows_around_the_network_proposal():
    import torch

    from nnsynth_spec.engine import Problem
    from nnsynth_spec.guide import PolicyNet, project

    m = model_from_text(LINE)
    s = spec_from_text("region goal = x in [3, 4]\nrequire F[0,3] goal\nprobability >= 0.5\n", m)
    problem = Problem(m, s)
    torch.manual_seed(3)
    net = PolicyNet(m, s.horizon, 1, (4,))
    cand, proposal = project(net, problem, 3)
    assert cand.shape == (3, 4, 3) and proposal.shape == (3, 1, 4)
    with torch.no_grad():
        logits = net.body(net.features(problem.grid.centres(), np.zeros(4, dtype=np.int64)))
    assert np.array_equal(proposal[0, 0], logits.argmax(dim=1).numpy())  # the most likely grid point
    for q in range(4):
        assert proposal[0, 0, q] in cand[0, q] and np.all(np.diff(cand[0, q]) == 1)


def test_network_action_lies_in_u_and_follows_the_proposal():
    import torch

    from nnsynth_spec.guide import PolicyNet

    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    torch.manual_seed(0)
    net = PolicyNet(m, 16, 1, (8,))
    x = np.random.default_rng(0).uniform(-10, 10, (50, 2))
    t = np.arange(50) % 16
    with torch.no_grad():
        u = net(x, t).numpy()
    assert np.all(u >= -1 - 1e-6) and np.all(u <= 1 + 1e-6)
    # a network sure of its grid point acts there
    with torch.no_grad():
        net.body[-1].bias.zero_()
        net.body[-1].weight.zero_()
        net.body[-1].bias[3] = 50.0  # u1: grid point 3 (-0.7)
        net.body[-1].bias[21 + 15] = 50.0  # u2: grid point 15 (0.5)
        u = net(x, t).numpy()
    assert np.allclose(u, [-0.7, 0.5], atol=1e-5)
    assert np.all(net.propose(net.features(x, t)) == np.ravel_multi_index((3, 15), (21, 21)))


def test_lift_memorises_a_controller():
    import torch

    from nnsynth_spec.engine import Problem
    from nnsynth_spec.guide import LIFT_TARGET, PolicyNet, lift, project

    m = model_from_text(LINE)
    s = spec_from_text("region goal = x in [3, 4]\nrequire F[0,3] goal\nprobability >= 0.5\n", m)
    problem = Problem(m, s)
    torch.manual_seed(0)
    net = PolicyNet(m, s.horizon, 1, (32, 32))
    rng = np.random.default_rng(1)
    controller = tuple(rng.integers(0, 5, (1, 4)) for _ in range(s.horizon))  # arbitrary, 12 pairs
    agreement = lift(net, problem, controller, epochs=400, seed=0)
    assert agreement >= LIFT_TARGET
    _, proposal = project(net, problem, 1)
    assert all(np.array_equal(proposal[t, 0], controller[t][0]) for t in range(s.horizon))


def test_coarsened_grid():
    from nnsynth_spec.guide import coarsened

    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    s = load_spec_for(m)
    cm, cs = coarsened(m, s, 4)
    assert cm.cell_counts == (10, 10) and cm.input_counts == m.input_counts
    assert cs.formula == s.formula and cm.dynamics == m.dynamics


def load_spec_for(model):
    from nnsynth_spec import load_spec

    return load_spec(MODELS / "robot2d" / "reach-avoid.ltl", model)


def test_guided_with_several_live_states_per_layer():
    from nnsynth_spec.engine import synthesize

    m = model_from_text(LINE)
    s = spec_from_text("region a = x in [0, 1]\nregion b = x in [3, 4]\nrequire F[0,2] a & F[0,3] b\n"
                       "probability >= 0.1\n", m)
    g = guided_synthesis(m, s, local_actions=2, iterations=2, epochs=5, lift_epochs=5, seed=1)
    assert max(len(layer) for layer in g.result.layers) > 1
    per_round = 2 * max(len(layer) for layer in g.result.layers[:-1])  # I^m per live state of the widest layer
    # round 0 the network's windows; later rounds also the windows around the previous controller
    assert g.result.actions_per_cell == (per_round if g.best_round == 0 else 2 * per_round)
    exhaustive = synthesize(m, s)
    assert np.all(g.result.v_init <= exhaustive.v_init + 1e-12)


def test_robot_lift_memorises_the_controller_and_stays_near_the_optimum():
    # the shipped robot: two rounds, one lift; the exhaustive optimum is V_avg 0.9940 (test_engine)
    from nnsynth_spec.guide import LIFT_TARGET

    m = load_model(MODELS / "robot2d" / "robot2d.nnm")
    g = guided_synthesis(m, load_spec_for(m))
    lifts = [r.lift_agreement for r in g.rounds if r.lift_agreement is not None]
    assert lifts and min(lifts) >= LIFT_TARGET
    assert g.summary()["lift_target_met"]
    assert g.v_avg >= 0.9940 - 0.02


RL_PLANE = PLANE + """cost u1^2 + u2^2
guide {
  update rl
  rl_steps 30
  rl_samples 400
  local_actions 3
  iterations 3
  hidden [32, 32]
}
"""
RL_SPEC = PLANE_SPEC.format(p=0.6)


def test_the_rl_update_learns_to_satisfy_the_spec_without_expert_data():
    from nnsynth_spec.bellman import Problem
    from nnsynth_spec.engine import synthesize
    from nnsynth_spec.guide import PolicyNet, reinforce

    model = model_from_text(RL_PLANE)
    spec = spec_from_text(RL_SPEC, model)
    problem = Problem(model, spec)
    import torch

    torch.manual_seed(0)
    net = PolicyNet(model, spec.horizon, 1, (32, 32))
    pg = reinforce(net, problem, steps=60, samples=400, learning_rate=3e-3, seed=0)
    assert pg.steps == 60 and pg.satisfied_last > pg.satisfied_first + 0.2
    assert pg.cost_first is not None and pg.cost_last is not None
    # the loop with it: no expert file, no coarse solve, within 0.02 of the exhaustive optimum
    guided = guided_synthesis(model, spec)
    assert guided.settings["update"] == "rl" and guided.settings["expert"] is None
    assert guided.bootstrap is not None and "reinforcement learning" in guided.bootstrap
    exhaustive = synthesize(model, spec, "exhaustive", problem=problem)
    assert guided.v_avg >= exhaustive.v_avg - 0.02


def test_update_is_a_word_of_the_guide_block():
    model = model_from_text(RL_PLANE)
    assert model.guide_setting("update") == "rl" and model.guide_setting("rl_steps") == 30
    assert "  update rl" in __import__("nnsynth_spec.model", fromlist=["format_model"]).format_model(model)
    with pytest.raises(Diagnostic) as info:
        model_from_text(RL_PLANE.replace("update rl", "update gradient"))
    assert info.value.code == "E251" and "imitation or rl" in info.value.message
    with pytest.raises(Diagnostic) as bare:
        model_from_text(RL_PLANE.replace("update rl", 'expert data'))
    assert bare.value.code == "E251"  # a path is quoted

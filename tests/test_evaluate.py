"""One-shot evaluation (case_agent.evaluate) with the policies (case_agent.policy's
interface: the NetworkPolicy, the ExpertPolicy): the episodes, the harness checked by the
expert, model runs in every progress mode, a batch of one (the policy node's) == the
batch, and scripts/evaluate.py."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from sim_helpers import load_script, script_status

from case_agent.checkpoint import save_checkpoint
from case_agent.evaluate import (EvalConfig, Episode, format_table, make_episodes, run_episodes,
                                 summarize)
from case_agent.expert_policy import ExpertPolicy
from case_agent.model import CaseModel, ModelConfig
from case_agent.network_policy import EnsemblePolicy, NetworkPolicy, ensemble_logits
from case_agent.policy import PROGRESS_MODES, Policy
from craft_sim import CraftConfig, CraftEnv
from craft_sim.world.rules import RULES
from craft_sim.oneshot.split import TEST, TRAIN, split_of
from craft_sim.oneshot.waypoint import waypoint_index

ROOT = Path(__file__).resolve().parents[1]
SIZES = (2, 3, 4, 5, 6, 7, 8)


pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    return make_episodes(EvalConfig(episodes=14, sizes=SIZES, seed=123))


def lively_model(variant: str = "case_ci_l", seed: int = 1) -> CaseModel:
    """A tiny untrained model whose greedy actions depend on its inputs (a plain random
    init is dominated by its biases and picks one action everywhere)."""
    torch.manual_seed(seed)
    model = CaseModel(ModelConfig(variant=variant, embed_dim=16, hidden=16))
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias"):
                p.zero_()
            else:
                p.mul_(2.0)
    return model.eval()


def initial_obs(e: Episode) -> np.ndarray:
    env = CraftEnv(CraftConfig())
    obs, _ = env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
    return obs


def replay(e: Episode) -> list[np.ndarray]:
    """The observations of the episode's own expert solution, replayed in CraftEnv."""
    env = CraftEnv(CraftConfig(max_steps=100_000))
    obs, info = env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
    assert not info["success"]
    out = [obs]
    for i, a in enumerate(e.expert_actions.tolist()):
        obs, _, terminated, truncated, _ = env.step(a)
        out.append(obs)
        assert terminated == (i == e.expert_length - 1) and not truncated
    return out


class Idle(Policy):
    """Always action 0 (a move off the grid or into a wall changes little): a policy that
    does nothing useful."""

    needs_state = False

    def prepare(self, goals, references, expert_lengths=None, sample_seed=None) -> None:
        pass

    def start(self, first_obs: np.ndarray) -> None:
        pass

    def act(self, obs, t, rows=None, states=None):
        return np.zeros(len(obs), dtype=np.int64), None

    def n_estimate(self, row: int = 0) -> int:
        return 0

    def problems(self) -> list[str]:
        return []


# --- the episodes ----------------------------------------------------------------------
def test_make_episodes_is_deterministic(episodes: list[Episode]) -> None:
    again = make_episodes(EvalConfig(episodes=14, sizes=SIZES, seed=123))
    assert len(again) == 14 and all(a.same_as(b) for a, b in zip(episodes, again))
    # Episode i does not depend on how many episodes are made, nor on the batch size.
    fewer = make_episodes(EvalConfig(episodes=3, sizes=SIZES, seed=123, batch=2))
    assert len(fewer) == 3 and all(a.same_as(b) for a, b in zip(episodes, fewer))
    other = make_episodes(EvalConfig(episodes=14, sizes=SIZES, seed=124))
    assert len(other) == 14 and not any(a.same_as(b) for a, b in zip(episodes, other))


def test_episodes_use_unseen_tasks_and_another_map(episodes: list[Episode]) -> None:
    assert [len(e.tasks) for e in episodes] == list(SIZES) * 2
    for e in episodes:
        assert split_of(e.tasks) == TEST, e.tasks
        assert e.reference.shape == (len(e.reference_actions) + 1, 33, 30, 3)
        assert e.reference.dtype == np.uint8 and e.goal.shape == (33, 30, 3)
        assert e.expert_length == len(e.expert_actions) >= 1
        # The reference is a demo of the same tasks on another map.
        assert not np.array_equal(e.reference[0], initial_obs(e))
    train_eps = make_episodes(EvalConfig(episodes=7, sizes=SIZES, split=TRAIN, seed=5))
    assert all(split_of(e.tasks) == TRAIN for e in train_eps)


def test_goal_is_the_last_frame_of_the_own_expert_solution(episodes: list[Episode]) -> None:
    for e in episodes:
        frames = replay(e)
        assert np.array_equal(frames[-1], e.goal)
        assert not np.array_equal(frames[0], e.goal)
        assert e.expert_length <= RULES.step_limit(len(e.tasks))


def test_config_checks() -> None:
    for bad in ({"progress": "nope"}, {"episodes": 0}, {"batch": 0}):
        with pytest.raises(ValueError):
            EvalConfig(**bad)
    with pytest.raises(ValueError, match="progress"):
        NetworkPolicy(lively_model(), k=4, progress="nope")
    with pytest.raises(ValueError, match="k must be"):
        NetworkPolicy(lively_model(), k=-1)
    with pytest.raises(ValueError, match="plan_source"):
        NetworkPolicy(lively_model("cpv_full"), k=4, plan_source="nope")
    # A CASE model has no to-do to take from the goal: said, not ignored.
    with pytest.raises(ValueError, match="plan_source is a CPV model's .*this model is case"):
        NetworkPolicy(lively_model("case"), k=4, plan_source="goal")
    with pytest.raises(ValueError, match="k must be"):
        ExpertPolicy(k=-1)


# --- the harness -----------------------------------------------------------------------
def test_the_expert_replays_its_own_solutions_everywhere(episodes: list[Episode]) -> None:
    """The expert policy, planning from the PRIVILEGED world states, takes exactly each
    episode's own expert solution (what --expert-replay reports)."""
    config = EvalConfig(episodes=14, sizes=SIZES, seed=123, progress="reference")
    expert = ExpertPolicy()
    result = run_episodes(episodes, expert, batch=5)  # several batches
    assert result["success"].all()
    assert np.array_equal(result["steps"], [e.expert_length for e in episodes])
    assert np.array_equal(result["size"], [len(e.tasks) for e in episodes])
    for e, taken in zip(episodes, result["actions"]):
        np.testing.assert_array_equal(taken, e.expert_actions)
    assert expert.plans == 14  # one plan each: every state was the predicted one
    summary = summarize(result, config, {"actor": "expert replay"})
    assert summary["success"] == 1.0 and summary["episodes"] == 14
    assert summary["privileged"] is False and summary["actor"] == "expert replay"
    assert sorted(summary["per_size"], key=int) == [str(s) for s in SIZES]
    for s, row in summary["per_size"].items():
        lengths = [e.expert_length for e in episodes if len(e.tasks) == int(s)]
        assert row == {"episodes": 2, "success": 1.0,
                       "mean_success_length": pytest.approx(float(np.mean(lengths)))}
    table = format_table(summary)
    assert "| all | 14 | 1.000 |" in table and "PRIVILEGED" not in table


def test_the_expert_reports_the_waypoint_of_its_expert_length(episodes: list[Episode]
                                                              ) -> None:
    e = episodes[3]
    expert = ExpertPolicy(k=2)
    with pytest.raises(RuntimeError, match="begin"):
        expert.act(initial_obs(e)[None], 0, states=[{}])
    with pytest.raises(ValueError, match="expert lengths"):
        expert.prepare(e.goal[None], [e.reference])
    expert.begin([e], initial_obs(e)[None])
    assert expert.n_estimate(0) == e.expert_length
    with pytest.raises(ValueError, match="world state"):
        expert.act(initial_obs(e)[None], 0)
    frames = replay(e)
    env = CraftEnv(CraftConfig())
    env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
    for t in range(e.expert_length):
        state = {"step": t, "tasks": list(e.tasks), "layout": env.layout(),
                 "events": dict(zip(RULES.events, env.world.events))}
        actions, idx = expert.act(frames[t][None], t, states=[state])
        assert actions.tolist() == [e.expert_actions[t]]
        assert idx.tolist() == [waypoint_index(t, e.expert_length, e.T, 2)]
        env.step(int(actions[0]))
    assert env.success and expert.problems() == []


def test_run_episodes_stops_at_the_step_limit(episodes: list[Episode]) -> None:
    """A policy that does nothing useful fails every episode, at the size's step limit."""
    result = run_episodes(episodes[:7], Idle())
    assert not result["success"].any()
    assert result["steps"].tolist() == [RULES.step_limit(s) for s in SIZES]
    assert [len(a) for a in result["actions"]] == result["steps"].tolist()
    summary = summarize(result, EvalConfig(episodes=7))
    assert summary["success"] == 0.0 and summary["mean_success_length"] is None
    assert all(row["mean_success_length"] is None for row in summary["per_size"].values())
    assert "| all | 7 | 0.000 | - |" in format_table(summary)


# --- models ----------------------------------------------------------------------------
@pytest.mark.parametrize("variant,progress", [(v, p) for p in PROGRESS_MODES
                                              for v in ("case", "case_ci_l")]
                         + [("cpv_full", "latent"), ("cpv_goal", "latent")])
def test_model_evaluation_end_to_end(episodes: list[Episode], variant: str,
                                     progress: str) -> None:
    config = EvalConfig(episodes=7, sizes=SIZES, seed=123, progress=progress, greedy=False)
    policy = NetworkPolicy(lively_model(variant), k=4, progress=progress, greedy=False, seed=0)
    result = run_episodes(episodes[:7], policy, batch=4)
    assert result["success"].dtype == bool and len(result["success"]) == 7
    assert (result["steps"] >= 1).all()
    assert (result["steps"] <= [RULES.step_limit(s) for s in SIZES]).all()
    summary = summarize(result, config)
    assert summary["privileged"] == (progress == "oracle")
    assert sorted(summary["per_size"], key=int) == [str(s) for s in SIZES]
    assert all(row["episodes"] == 1 for row in summary["per_size"].values())
    assert ("PRIVILEGED" in format_table(summary)) == (progress == "oracle")
    json.dumps(summary)  # serializable as is


def test_oracle_needs_the_expert_lengths(episodes: list[Episode]) -> None:
    e = episodes[0]
    policy = NetworkPolicy(lively_model(), k=4, progress="oracle")
    with pytest.raises(ValueError, match="expert lengths"):
        policy.prepare(e.goal[None], [e.reference])
    with pytest.raises(ValueError, match="one each per episode"):
        NetworkPolicy(lively_model(), k=4).prepare(e.goal[None], [e.reference, e.reference])
    with pytest.raises(ValueError, match="at least 2 frames"):
        NetworkPolicy(lively_model(), k=4).prepare(e.goal[None], [e.reference[:1]])


# --- a batch of one == the batch -------------------------------------------------------
def single_policies(model: CaseModel, eps: Sequence[Episode], progress: str, k: int = 4,
                    **kwargs: Any) -> list[NetworkPolicy]:
    """One policy per episode, begun on it alone (as the policy node does)."""
    singles = []
    for e in eps:
        policy = NetworkPolicy(model, k=k, progress=progress, greedy=True, **kwargs)
        policy.begin([e], initial_obs(e)[None])
        singles.append(policy)
    return singles


class Checking(Policy):
    """Plays the expert (so the states are varied) and checks, at each step, that the
    network batch's actions and waypoints are those of a batch of one per episode."""

    needs_state = True

    def __init__(self, model: CaseModel, progress: str) -> None:
        self.model, self.progress = model, progress
        self.expert = ExpertPolicy()
        self.batch = NetworkPolicy(model, k=4, progress=progress, greedy=True)
        self.seen: set[int] = set()
        self.checked = 0

    def prepare(self, goals, references, expert_lengths=None, sample_seed=None) -> None:
        for p in (self.expert, self.batch):
            p.prepare(goals, references, expert_lengths, sample_seed)
        self.singles = [NetworkPolicy(self.model, k=4, progress=self.progress, greedy=True)
                        for _ in goals]
        for i, p in enumerate(self.singles):
            p.prepare(goals[i:i + 1], [references[i]], expert_lengths[i:i + 1])
        self.references, self.lengths = references, expert_lengths

    def start(self, first_obs: np.ndarray) -> None:
        for p in (self.expert, self.batch):
            p.start(first_obs)
        for i, p in enumerate(self.singles):
            p.start(first_obs[i:i + 1])

    def act(self, obs, t, rows=None, states=None):
        together, idx = self.batch.act(obs, t, rows)
        logits, logits_idx = self.batch.logits(obs, t, rows)
        for j, r in enumerate(rows.tolist()):
            one, one_idx = self.singles[r].act(obs[j:j + 1], t)
            one_logits, _ = self.singles[r].logits(obs[j:j + 1], t)
            assert one[0] == together[j], (r, t)
            torch.testing.assert_close(one_logits[0], logits[j], rtol=1e-5, atol=1e-5)
            if self.model.config.is_cpv:
                assert idx is None and one_idx is None
            else:
                assert one_idx[0] == idx[j] == logits_idx[j]
                if self.progress != "latent":
                    n = self.lengths[r] if self.progress == "oracle" else None
                    T = len(self.references[r]) - 1
                    assert idx[j] == waypoint_index(t, T if n is None else n, T, 4)
            self.seen.add(int(one[0]))
            self.checked += 1
        return self.expert.act(obs, t, rows, states)

    def n_estimate(self, row: int = 0) -> int:
        return self.batch.n_estimate(row)

    def problems(self) -> list[str]:
        return self.expert.problems()


@pytest.mark.parametrize("variant", ("case_ci_l", "case", "cpv_full"))
@pytest.mark.parametrize("progress", PROGRESS_MODES)
def test_a_batch_of_one_equals_the_batch_on_expert_states(episodes: list[Episode],
                                                          variant: str, progress: str) -> None:
    """Along the expert's own trajectories (varied states), each step: the network over
    all episodes (row by row) == a batch of one per episode, actions, logits and the
    waypoint index returned (the one the logits used)."""
    model = lively_model(variant)
    eps = episodes[:5]
    checking = Checking(model, progress)
    result = run_episodes(eps, checking)
    assert result["success"].all()
    assert checking.checked == sum(e.expert_length for e in eps)
    assert len(checking.seen) >= 2  # the model's choice does depend on the state


@pytest.mark.parametrize("progress", PROGRESS_MODES)
def test_one_episode_alone_equals_batched_evaluation(episodes: list[Episode],
                                                     progress: str) -> None:
    """Closed loop: a policy playing one episode alone in CraftEnv (as the node does)
    takes the same actions as the batched evaluation of several episodes, and as a batch
    of one."""
    model = lively_model()
    eps = [e for e in episodes if len(e.tasks) <= 4]
    result = run_episodes(eps, NetworkPolicy(model, k=4, progress=progress, greedy=True))
    batched = [a.tolist() for a in result["actions"]]
    for r, e in enumerate(eps):
        policy = single_policies(model, [e], progress)[0]
        env = CraftEnv(CraftConfig())
        obs, _ = env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
        own, t, done = [], 0, False
        while not done:
            a = int(policy.act(obs[None], t)[0][0])
            own.append(a)
            obs, _, terminated, truncated, _ = env.step(a)
            t += 1
            done = terminated or truncated
        assert own == batched[r], (r, e.tasks)
        assert env.success == bool(result["success"][r]) and t == result["steps"][r]
    assert len({a for actions in batched for a in actions}) >= 2
    single = run_episodes(eps[:2], NetworkPolicy(model, k=4, progress=progress, greedy=True),
                          batch=1)
    assert [a.tolist() for a in single["actions"]] == batched[:2]
    # Sampling (not greedy): the same seed draws the same actions for one episode.
    e = eps[0]
    sampled = run_episodes([e], NetworkPolicy(model, k=4, progress=progress, greedy=False,
                                              seed=7))["actions"][0].tolist()
    alone = NetworkPolicy(model, k=4, progress=progress, greedy=False, seed=7)
    alone.begin([e], initial_obs(e)[None])
    env = CraftEnv(CraftConfig())
    obs, _ = env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
    for t, want in enumerate(sampled):
        a = int(alone.act(obs[None], t)[0][0])
        assert a == want, t
        obs, *_ = env.step(a)
    assert len(set(sampled)) >= 2


def test_network_policy_basics(tmp_path: Path, episodes: list[Episode]) -> None:
    model = lively_model()
    policy = NetworkPolicy(model, k=3, progress="reference")
    assert policy.k == 3 and policy.progress == "reference" and not policy.needs_state
    e = episodes[0]
    with pytest.raises(RuntimeError, match="begin"):
        policy.act(initial_obs(e)[None], 0)
    with pytest.raises(RuntimeError, match="prepare"):
        policy.start(initial_obs(e)[None])
    policy.begin([e], initial_obs(e)[None])
    assert policy.n_estimate(0) == len(e.reference) - 1
    assert policy.act(initial_obs(e)[None], 0)[1].tolist() == [min(3, len(e.reference) - 1)]
    assert policy.problems() == []
    assert single_policies(model, [e], "oracle")[0].n_estimate(0) == e.expert_length
    assert single_policies(model, [e], "latent")[0].n_estimate(0) == 0  # uses no N
    # From a checkpoint: k defaults to the training run's; a bad path names the file.
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, train_config={"k": 2})
    assert NetworkPolicy.from_checkpoint(path).k == 2
    assert NetworkPolicy.from_checkpoint(path, k=5, progress="latent").k == 5
    with pytest.raises(ValueError, match="nope.pt"):
        NetworkPolicy.from_checkpoint(tmp_path / "nope.pt")
    cpv = NetworkPolicy(lively_model("cpv_full"), k=4)
    cpv.begin([e], initial_obs(e)[None])
    actions, idx = cpv.act(initial_obs(e)[None], 0)
    assert idx is None and actions.shape == (1,)  # CPV uses no waypoint


def test_an_ensemble_acts_on_the_mean_of_its_members_log_probabilities(
        tmp_path: Path, episodes: list[Episode], capsys: pytest.CaptureFixture) -> None:
    """EnsemblePolicy: its logits are ensemble_logits of its members' (each with its own
    waypoints); two copies of one model act as that model does, greedy and sampled with
    the same seed. Refused, with the reason: one model, or models of two variants."""
    a, b = lively_model(seed=1), lively_model(seed=2)
    eps = episodes[:3]
    first = np.stack([initial_obs(e) for e in eps])

    def begun(policy: Policy) -> Policy:
        policy.begin(eps, first)
        return policy

    pair = begun(EnsemblePolicy([a, b], k=3, progress="latent"))
    alone = [begun(NetworkPolicy(m, k=3, progress="latent")) for m in (a, b)]
    logits, idx = pair.logits(first, 0)
    each = [p.logits(first, 0) for p in alone]
    torch.testing.assert_close(logits, ensemble_logits([x for x, _ in each]))
    assert idx.tolist() == each[0][1].tolist()  # the first member's waypoints
    for greedy in (True, False):
        twice = run_episodes(eps, EnsemblePolicy([a, a], k=3, greedy=greedy, seed=5))
        once = run_episodes(eps, NetworkPolicy(a, k=3, greedy=greedy, seed=5))
        assert [x.tolist() for x in twice["actions"]] == [x.tolist() for x in once["actions"]]
    with pytest.raises(ValueError, match="at least 2 models"):
        EnsemblePolicy([a], k=3)
    with pytest.raises(ValueError, match="one variant"):
        EnsemblePolicy([a, lively_model("cpv_full")], k=3)
    # From checkpoints: k from the first; scripts/evaluate.py --ensemble refuses another k.
    paths = [tmp_path / "a.pt", tmp_path / "b.pt", tmp_path / "b_k5.pt"]
    save_checkpoint(paths[0], a, train_config={"k": 2})
    save_checkpoint(paths[1], b, train_config={"k": 2})
    save_checkpoint(paths[2], b, train_config={"k": 5})
    assert EnsemblePolicy.from_checkpoints(paths[:2]).k == 2
    out = tmp_path / "ensemble.json"
    script = load_script("evaluate")  # in this process: no second torch import
    assert script.main(["--checkpoint", str(paths[0]), "--ensemble", str(paths[1]),
                        "--episodes", "7", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["ensemble"] == [str(paths[1])]
    capsys.readouterr()
    assert script.main(["--checkpoint", str(paths[0]), "--ensemble", str(paths[2]),
                        "--episodes", "7"]) == 2
    assert "b_k5.pt: trained with another k" in capsys.readouterr().err


def test_sampling_temperature(episodes: list[Episode]) -> None:
    """Sampled actions come from softmax(logits / temperature): near 0 they are the argmax,
    very high they cover every action; a temperature that is not a finite number > 0 is
    refused, naming it."""
    model = lively_model()
    e = episodes[0]
    n = 64  # the same first observation 64 times: 64 draws from one distribution
    obs = np.repeat(initial_obs(e)[None], n, axis=0)

    def first_actions(**kwargs: object) -> np.ndarray:
        policy = NetworkPolicy(model, k=3, progress="reference", **kwargs)
        policy.begin([e] * n, obs)
        return policy.act(obs, 0)[0]

    greedy = first_actions(greedy=True)
    assert len(set(greedy.tolist())) == 1
    assert first_actions(temperature=1e-4).tolist() == greedy.tolist()
    assert len(set(first_actions(temperature=1e4).tolist())) >= 5
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
            NetworkPolicy(model, k=3, temperature=bad)


# --- scripts/evaluate.py ---------------------------------------------------------------
def run_script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), *args,
                           "--threads", "1"], capture_output=True, text=True, timeout=180)


# The script as a user runs it, telling at its exit whether it imported torch.
REPORT_TORCH = ("import atexit, runpy, sys\n"
                "atexit.register(lambda: print('torch imported:', 'torch' in sys.modules, "
                "file=sys.stderr))\n"
                "sys.argv = sys.argv[1:]\n"
                "runpy.run_path(sys.argv[0], run_name='__main__')\n")


def test_evaluate_script_expert_replay(tmp_path: Path) -> None:
    out = tmp_path / "deep" / "eval.json"
    script = str(ROOT / "scripts" / "evaluate.py")
    proc = subprocess.run([sys.executable, "-c", REPORT_TORCH, script, "--expert-replay",
                           "--episodes", "14", "--out", str(out)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The expert needs no torch, nor does the refusal of a bad flag (a model needs it).
    assert proc.stderr.splitlines()[-1] == "torch imported: False", proc.stderr[-3000:]
    refused = subprocess.run([sys.executable, "-c", REPORT_TORCH, script, "--episodes", "x"],
                             capture_output=True, text=True, timeout=180)
    assert refused.returncode == 2 and "--episodes" in refused.stderr, refused.stderr
    assert refused.stderr.splitlines()[-1] == "torch imported: False", refused.stderr
    summary = json.loads(out.read_text())
    assert summary["success"] == 1.0 and summary["episodes"] == 14
    assert summary["actor"] == "expert replay"
    assert sorted(summary["per_size"], key=int) == [str(s) for s in SIZES]
    assert "| all | 14 | 1.000 |" in proc.stdout


def test_evaluate_script_with_a_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(path, lively_model("case"), train_config={"k": 3})
    out = tmp_path / "eval.json"
    proc = run_script("--checkpoint", str(path), "--episodes", "4", "--sizes", "2", "3",
                      "--progress", "oracle", "--greedy", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(out.read_text())
    assert summary["privileged"] is True and summary["variant"] == "case"
    assert summary["k"] == 3 and summary["episodes"] == 4 and summary["temperature"] == 1.0
    assert sorted(summary["per_size"]) == ["2", "3"]
    assert "PRIVILEGED" in proc.stdout
    # It records no split and its data is not at hand: evaluated, but said and recorded.
    assert summary["split_checked"] is False
    assert (f"warning: {path} records no data split and its training data is not at hand: "
            f"cannot check that the test split (0.2)") in proc.stderr, proc.stderr



def test_the_cited_evaluate_commands_parse_as_before() -> None:
    """The command lines the docs cite (the argparse flags of before tyro) give the same
    settings."""
    script = load_script("evaluate")
    cmd = script.parse_args(
        "--checkpoint case_agent/checkpoints/default.pt --episodes 700 --progress latent "
        "--threads 1 --seed 20000 --split train --greedy --lookahead latent".split())
    assert cmd.checkpoint == Path("case_agent/checkpoints/default.pt")
    assert cmd.evaluation == EvalConfig(episodes=700, progress="latent", seed=20000,
                                        split="train", greedy=True)
    assert (cmd.threads, cmd.lookahead, cmd.k, cmd.expert_replay) == (1, "latent", None, False)
    cmd = script.parse_args(
        "--expert-replay --sizes 2 3 --test-fraction 0.3 --k 2 --plan-source goal --mask-noop "
        "--reference own_map --batch 7 --out x/e.json".split())
    assert cmd.expert_replay and cmd.mask_noop and (cmd.k, cmd.plan_source) == (2, "goal")
    assert cmd.evaluation == EvalConfig(sizes=(2, 3), test_fraction=0.3, reference="own_map",
                                        batch=7)
    assert cmd.out == Path("x/e.json")


def test_the_network_defaults_to_the_policy_the_checkpoint_records(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(path, lively_model("case"), train_config={"k": 1},
                    policy={"k": 3, "progress": "reference"})
    agent = NetworkPolicy.from_checkpoint(path)
    assert (agent.k, agent.progress) == (3, "reference")
    agent = NetworkPolicy.from_checkpoint(path, k=0, progress="oracle")  # given: they win
    assert (agent.k, agent.progress) == (0, "oracle")
    old = tmp_path / "old.pt"  # from before the policy record: its trained k, latent
    save_checkpoint(old, lively_model("case"), train_config={"k": 2})
    agent = NetworkPolicy.from_checkpoint(old)
    assert (agent.k, agent.progress) == (2, "latent")


def test_evaluate_script_defaults_to_the_policy_the_checkpoint_records(tmp_path: Path
                                                                       ) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(path, lively_model("case"), train_config={"k": 1},
                    policy={"k": 3, "progress": "reference"})
    out = tmp_path / "eval.json"
    common = ("--checkpoint", str(path), "--episodes", "2", "--sizes", "2", "--out", str(out))
    proc = run_script(*common)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(out.read_text())
    assert summary["k"] == 3 and summary["config"]["progress"] == "reference"
    # A flag wins over the record.
    proc = run_script(*common, "--k", "0", "--progress", "latent")
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(out.read_text())
    assert summary["k"] == 0 and summary["config"]["progress"] == "latent"
    # A bad record: refused, naming the file.
    bad = tmp_path / "bad_policy.pt"
    save_checkpoint(bad, lively_model("case"), policy={"k": 2, "progress": "psychic"})
    proc = run_script("--checkpoint", str(bad), "--episodes", "2")
    assert proc.returncode == 2 and "bad_policy.pt: bad policy record" in proc.stderr, \
        proc.stderr


def test_evaluate_script_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Each bad input exits 2 naming what was wrong. The first case runs the script as a
    user does (the status passed on by sys.exit); the others call its main() in this
    process, as a subprocess each would import torch again (2-3 s each)."""
    missing = tmp_path / "missing.pt"
    proc = run_script("--checkpoint", str(missing), "--episodes", "2")
    assert proc.returncode == 2 and str(missing) in proc.stderr, proc.stderr

    def status_and_stderr(*args: str) -> tuple[int, str]:
        capsys.readouterr()
        code = script_status("evaluate", args)
        # tyro's box, unwrapped: its frame and line breaks fall anywhere in a message
        return code, " ".join(capsys.readouterr().err.replace("\u2502", " ").split())

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    code, err = status_and_stderr("--checkpoint", str(bad), "--episodes", "2")
    assert code == 2 and str(bad) in err, err
    for args, message in (((), "give --checkpoint or --expert-replay"),
                          (("--expert-replay", "--checkpoint", str(bad)), "one of them"),
                          (("--expert-replay", "--episodes", "0"), "episodes and batch must"),
                          (("--expert-replay", "--split", "dev"), "split must be"),
                          (("--expert-replay", "--sizes"), "sizes must name"),
                          (("--expert-replay", "--sizes", "0"), "each 1..16 (the rules' "
                           "largest), got [0]"),
                          (("--expert-replay", "--sizes", "3", "60"), "got [3, 60]"),
                          (("--expert-replay", "--seed", "-1"), "seed must be >= 0, got -1"),
                          (("--expert-replay", "--threads", "-1"),
                           "threads must be >= 0, got -1"),
                          (("--expert-replay", "--no-such-flag"), "Unrecognized options")):
        code, err = status_and_stderr(*args)
        assert code == 2 and message in err, (args, err)
    # An output it could not write is refused before the episodes, not after them.
    code = script_status("evaluate", ["--expert-replay", "--episodes", "2", "--out",
                                      "/proc/x/e.json"])
    out, err = capsys.readouterr()
    assert code == 2 and "error: --out /proc/x/e.json: cannot write it" in err, err
    assert "episodes made" not in out and "success" not in out, out
    good = tmp_path / "good.pt"
    save_checkpoint(good, lively_model("case"), train_config={"k": 3})
    code, err = status_and_stderr("--checkpoint", str(good), "--episodes", "2",
                                  "--temperature", "0")
    assert code == 2 and "temperature must be a finite number > 0" in err, err


def test_own_map_reference_is_the_episodes_own_solution_and_privileged() -> None:
    from case_agent.evaluate import make_episodes, summarize

    cfg = EvalConfig(episodes=4, reference="own_map")
    for e in make_episodes(cfg):
        env = CraftEnv()
        obs, _ = env.reset(options={"tasks": list(e.tasks), "layout": e.layout})
        frames = [obs]
        for a in e.expert_actions:
            frames.append(env.step(int(a))[0])
        assert np.array_equal(np.stack(frames), e.reference)
        assert np.array_equal(e.reference[-1], e.goal)
    result = {"success": np.array([True]), "steps": np.array([3]), "size": np.array([2])}
    assert summarize(result, cfg)["privileged"]
    assert not summarize(result, EvalConfig(episodes=4))["privileged"]
    with pytest.raises(ValueError, match="reference"):
        EvalConfig(reference="nope")


def test_evaluation_uses_the_split_the_checkpoint_was_trained_on(tmp_path: Path) -> None:
    from case_agent.checkpoint import training_test_fraction

    path = tmp_path / "m.pt"
    save_checkpoint(path, lively_model("case"), train_config={"k": 3},
                    data_split={"test_fraction": 0.3})
    out = tmp_path / "eval.json"
    proc = run_script("--checkpoint", str(path), "--episodes", "2", "--sizes", "2",
                      "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["config"]["test_fraction"] == 0.3
    assert json.loads(out.read_text())["split_checked"] is True
    assert "warning" not in proc.stderr, proc.stderr
    # Another split would count training multisets as unseen: refused, naming both.
    proc = run_script("--checkpoint", str(path), "--episodes", "2", "--test-fraction", "0.2")
    assert proc.returncode == 2 and "0.2" in proc.stderr and "0.3" in proc.stderr, proc.stderr
    # Older checkpoints: read from the training data's meta.json when it is at hand.
    data = tmp_path / "data"
    data.mkdir()
    (data / "meta.json").write_text(json.dumps({"config": {"test_fraction": 0.25}}))
    assert training_test_fraction({"train_config": {"data": str(data)}}) == 0.25
    assert training_test_fraction({"train_config": {"data": str(tmp_path / "gone")}}) is None
    assert training_test_fraction({}) is None
    # A meta.json that says nothing readable: an error naming it, from the script too.
    (data / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"meta.json \(the checkpoint's training data\)"):
        training_test_fraction({"train_config": {"data": str(data)}})
    old = tmp_path / "old.pt"
    save_checkpoint(old, lively_model("case"), train_config={"k": 3, "data": str(data)})
    proc = run_script("--checkpoint", str(old), "--episodes", "2")
    assert proc.returncode == 2 and "cannot read its config.test_fraction" in proc.stderr, \
        proc.stderr[-2000:]


def test_diagnose_script_reports_the_failures(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(path, lively_model("case_ci"), train_config={"k": 2})
    for progress in ("reference", "latent"):
        proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "diagnose.py"),
                               "--checkpoint", str(path), "--episodes", "7",
                               "--progress", progress], capture_output=True, text=True,
                              timeout=180)
        assert proc.returncode == 0, proc.stderr[-3000:]
        d = json.loads(proc.stdout)
        assert d["episodes"] == 7 and d["failed"] == round(7 * (1 - d["success"]))
        if d["failed"]:
            n = d["failed"]
            assert (d["failed_stuck_in_one_cell_last_50_steps"]
                    + d["failed_oscillating_between_two_cells"] + d["failed_moving_around"]) == n
            assert 0.0 <= d["share_of_steps_with_waypoint_at_the_reference_end"]["failed"] <= 1
        assert sum(d["action_distribution"].values()) == pytest.approx(1.0, abs=0.01)
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "diagnose.py"),
                           "--checkpoint", str(tmp_path / "missing.pt")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "missing.pt" in proc.stderr
    # Without --progress: the mode the checkpoint records.
    save_checkpoint(path, lively_model("case_ci"), policy={"k": 2, "progress": "reference"})
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "diagnose.py"),
                           "--checkpoint", str(path), "--episodes", "2"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout)["progress"] == "reference"


# --- the shipped checkpoint's evaluation, pinned ----------------------------------------
# The per-episode actions of `scripts/evaluate.py --checkpoint case_agent/checkpoints/
# default.pt --episodes 14 --threads 1` (and the flags below): sha256 of
# json.dumps(per-episode action lists)[:16], successes, total steps. A change of the policy
# code that changes a single action fails here. First recorded before the policy redesign
# (issue 10) and held through it; re-recorded, by the same code, when default.pt became
# the recipe's seed 1 (issue 9: the best of 3 seeds), again when it became st21, when it
# became st21's seed 1, and when it became st12 (session 28).
PINNED = {
    "default": ({}, "1604ce3f36fd8c0e", 13, 684),
    "greedy": ({"greedy": True}, "ad0cb62d6694e7c5", 12, 942),
    "lookahead latent": ({"lookahead": "latent"}, "4fd1eff797df920b", 13, 676),
    "oracle": ({"progress": "oracle"}, "f2ec61c007696403", 13, 808),
    "expert": (None, "2dd0ddda23b77f6b", 14, 430),
}


@pytest.mark.parametrize("run", sorted(PINNED))
def test_the_shipped_checkpoints_evaluation_is_unchanged(run: str) -> None:
    import hashlib

    from case_agent.checkpoint import load_checkpoint, policy_defaults
    from case_agent.checkpoint import training_test_fraction
    from case_agent.policy import DEFAULT_CHECKPOINT

    flags, digest, successes, steps = PINNED[run]
    payload = load_checkpoint(DEFAULT_CHECKPOINT)
    recorded = policy_defaults(payload, DEFAULT_CHECKPOINT)
    flags = {} if flags is None else flags
    # What scripts/evaluate.py does with these flags (its defaults: the checkpoint's).
    config = EvalConfig(episodes=14, progress=flags.get("progress", recorded.progress),
                        greedy=flags.get("greedy", False),
                        test_fraction=training_test_fraction(payload))
    if PINNED[run][0] is None:
        policy: Policy = ExpertPolicy()
    else:
        policy = NetworkPolicy.from_checkpoint(DEFAULT_CHECKPOINT, k=recorded.k,
                                               progress=config.progress, greedy=config.greedy,
                                               seed=config.seed,
                                               lookahead=flags.get("lookahead", "fixed"))
    result = run_episodes(make_episodes(config), policy, batch=config.batch)
    actions = [a.tolist() for a in result["actions"]]
    got = hashlib.sha256(json.dumps(actions).encode()).hexdigest()[:16]
    assert (got, int(result["success"].sum()), int(result["steps"].sum())) == (
        digest, successes, steps)

"""SafetyShield: intervention, pass-through, fail-safe, one batched call per imagined step, bad input."""

from __future__ import annotations

import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import pytest

import fwm_gym  # noqa: F401  (registers the real worlds)
from fwm_gym.gym.shield import SafetyShield, box_candidates
from fwm_gym.pipeline.observation import latent_space
from fwm_gym.predict import KinematicPredictor
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest


class PushPredictor(BasePredictor):
    """A deterministic kinematic cart pole: constant velocity, plus a turn of the pole about the
    cart of ``kick`` radians per step per step, to the left for action 1 (pushing the cart right
    swings the pole back left) and to the right for action 0. It knows nothing of the real
    physics but the sign of the action's effect, which is what the shield's decision needs."""

    batched = True

    def __init__(self, kick: float = 0.02):
        super().__init__()
        self.kick = kick
        self.calls: list[int] = []

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        self.calls.append(len(requests))
        out = []
        for r in requests:
            h = r.history
            cart, pole = r.names.index("cart"), r.names.index("pole")
            nxt = 2 * h[-1] - h[-2] if len(h) > 1 else h[-1].copy()
            rel = h[-1, pole] - h[-1, cart]
            radius = math.hypot(*rel)
            angle = math.atan2(rel[0], -rel[1])  # 0 upright, > 0 leaning right (image y grows down)
            rate = 0.0 if len(h) < 2 else angle - math.atan2(*(h[-2, pole] - h[-2, cart]) * [1, -1])
            angle += rate + (-self.kick if int(r.actions[-1]) == 1 else self.kick)
            nxt[pole] = nxt[cart] + radius * np.array([math.sin(angle), -math.cos(angle)])
            out.append(Prediction(nxt, None, {}))
        return out


class Broken(BasePredictor):
    batched = True

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        raise RuntimeError("model server went away")


class Wild(BasePredictor):
    """Answers a jump far past the step bound: the guard falls back (counted)."""

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        return [Prediction(r.history[-1] + 1000.0) for r in requests]


def _cartpole(**kwargs) -> SafetyShield:
    return SafetyShield(gym.make("fwm/CartPolePixels-v0", terminate=False), **{"world": "cartpole", **kwargs})


def _falling(env: SafetyShield) -> None:
    """The real pole at 35 degrees, falling right at 1.5 rad/s (one real frame of history)."""
    env.reset(seed=0, options={"state": [0.0, 0.0, 0.61, 1.5]})


def test_intervenes_when_the_proposed_action_is_predicted_unsafe():
    predictor = PushPredictor()
    env = _cartpole(predictor=predictor, k=10, threshold=0.5)
    _falling(env)
    _, _, _, _, info = env.step(0)  # pushing left lets the pole fall on to the right
    shield = info["shield"]
    assert shield["status"] == "ok" and shield["candidates"] == [0, 1]
    assert shield["risk"][0] == 1.0 and shield["risk"][1] < 1.0
    assert shield["intervened"] and shield["action"] == 1 and shield["reason"] == "replaced"
    assert shield["interventions"] == 1 and shield["predictor_calls"] == 10
    assert info["state"][1] > 0  # the real cart was pushed right: action 1 was taken


def test_passes_through_when_safe():
    env = _cartpole(predictor=PushPredictor(), k=5)
    env.reset(seed=0)  # upright
    for action in (0, 1, 0, 1):
        _, _, _, _, info = env.step(action)
        assert info["shield"]["risk"] == [0.0, 0.0]
        assert not info["shield"]["intervened"] and info["shield"]["action"] == action


def test_an_action_blind_predictor_finds_no_safer_candidate():
    env = _cartpole(predictor=KinematicPredictor("constant-velocity"), k=10)
    _falling(env)
    for _ in range(3):
        _, _, _, _, info = env.step(0)
    shield = info["shield"]
    assert shield["risk"] == [1.0, 1.0] and shield["reason"] == "no_safer_candidate" and not shield["intervened"]


def test_one_batched_predict_call_per_imagined_step():
    predictor = PushPredictor()
    env = _cartpole(predictor=predictor, k=7)
    env.reset(seed=1)
    env.step(1)
    env.step(0)
    assert predictor.calls == [2] * 14  # k calls per real step, each over both candidates


@pytest.mark.parametrize("fallback, expected", [("pass", 0), ("default", 1)])
def test_failing_predictor_follows_the_fallback_policy(fallback, expected):
    env = _cartpole(predictor=Broken(), fallback=fallback, default_action=1 if fallback == "default" else None)
    env.reset(seed=0)
    _, _, _, _, info = env.step(0)
    shield = info["shield"]
    assert shield["status"] == "failed" and "model server went away" in shield["reason"]
    assert shield["policy"] == fallback and shield["action"] == expected and shield["failures"] == 1
    assert shield["risk"] is None and shield["intervened"] == (expected != 0)


def test_guard_fallback_counts_as_a_failure():
    env = _cartpole(predictor=Wild(), k=3)
    env.reset(seed=0)
    env.step(0)
    _, _, _, _, info = env.step(1)
    shield = info["shield"]
    assert shield["status"] == "failed" and shield["fallbacks"] == 6 and "constant velocity" in shield["reason"]
    assert shield["action"] == 1 and shield["failures"] == 2


def test_samples_give_fractions_and_deterministic_predictors_one_rollout():
    env = _cartpole(predictor=KinematicPredictor("constant-velocity"), samples=8)
    assert env.samples == 1  # deterministic: one rollout per candidate


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold": 1.5}, r"threshold in \[0, 1\]"),
        ({"threshold": -0.1}, r"threshold in \[0, 1\]"),
        ({"k": 0}, "k >= 1"),
        ({"fallback": "hold"}, r"fallback in \['pass', 'default'\]"),
        ({"fallback": "default"}, "needs a default_action"),
        ({"fallback": "default", "default_action": 5}, "needs a default_action"),
        ({"m": 0}, "m >= 1"),
        ({"samples": 0}, "samples >= 1"),
        ({"candidates": [0, 3]}, "candidate actions"),
        ({"world": "pong"}, "world name in"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _cartpole(predictor="constant-velocity", **kwargs)


def test_action_outside_the_space():
    env = _cartpole(predictor="constant-velocity")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Expected an action in"):
        env.step(2)


def test_objects_out_of_view_fail_safe():
    """The cart off the frame: nothing to imagine from is a reported failure, not a guess."""
    env = _cartpole(predictor="constant-velocity", k=3)
    env.reset(seed=0, options={"state": [5.0, 0.0, 0.0, 0.0]})
    _, _, _, _, info = env.step(1)
    assert info["shield"]["status"] == "failed" and "Segmentation found no" in info["shield"]["reason"]
    assert info["shield"]["action"] == 1 and info["shield"]["failures"] == 1


def test_lander_candidates():
    env = SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor="constant-velocity", k=3)
    env.reset(seed=0)
    _, _, _, _, info = env.step(2)
    assert info["shield"]["status"] == "ok" and info["shield"]["candidates"] == [0, 1, 2, 3] and len(info["shield"]["risk"]) == 4


def test_a_heading_point_outside_the_frame_is_not_out_of_view():
    """The lander starts at the frame's top edge with its nose (a heading point, computed from
    the hull's mask) about 10 px above it: its rollouts are not unsafe for that."""
    env = SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor="constant-velocity", k=3)
    env.reset(seed=50001)
    _, _, _, _, info = env.step(0)
    xy, _ = env.perception.latents(list(env._frames))
    nose = env.world.world_spec.object_names.index("lander_nose")
    assert xy[-1][nose][1] < 0 <= xy[-1][1 - nose][1]  # the nose above the frame, the hull in it
    assert info["shield"]["status"] == "ok" and info["shield"]["risk"] == [0.0, 0.0, 0.0, 0.0]


def test_box_candidates():
    space = gym.spaces.Box(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), dtype=np.float64)
    got = [c.tolist() for c in box_candidates(space, np.array([0.3, 1.9]))]
    assert got == [[0.3, 1.9], [0.0, 1.0], [-1.0, 1.0], [1.0, 1.0], [0.0, 0.0], [0.0, 2.0]]
    with pytest.raises(ValueError, match="bounded Box"):
        box_candidates(gym.spaces.Box(-np.inf, np.inf, (1,)), np.zeros(1))


def test_example_runs(capsys, monkeypatch):
    import runpy
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "shield_controller.py"
    monkeypatch.setattr(sys, "argv", [str(example), "--episodes", "1", "--steps", "10"])
    runpy.run_path(str(example), run_name="__main__")
    out = capsys.readouterr().out
    assert "without the shield: " in out and "with the shield: " in out and "interventions" in out


class Shrinking(BasePredictor):
    """Pulls the pole's centroid to 5% of its distance from the cart and 0.025 px right each
    step: alone, the pole reads as past 45 degrees at the third step (86 degrees); kept at its
    length from the cart (the spec's rigid link), it leans about 2 degrees more per step."""

    batched = True

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        out = []
        for r in requests:
            nxt = r.history[-1].copy()
            cart, pole = r.names.index("cart"), r.names.index("pole")
            nxt[pole] = nxt[cart] + 0.05 * (nxt[pole] - nxt[cart]) + [0.025, 0.0]
            out.append(Prediction(nxt, None, {}))
        return out


def test_imagined_rollouts_keep_the_pole_length():
    env = _cartpole(predictor=Shrinking(), k=5)
    env.reset(seed=0)  # upright
    _, _, _, _, info = env.step(0)
    assert info["shield"]["risk"] == [0.0, 0.0]


class Runaway(BasePredictor):
    """Moves everything 20 px right per step: the pole stays upright, the cart leaves the frame."""

    batched = True

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        return [Prediction(r.history[-1] + [20.0, 0.0], None, {}) for r in requests]


@pytest.mark.parametrize("keep_in_view, risk", [(True, [1.0, 1.0]), (False, [0.0, 0.0])])
def test_leaving_the_frame_is_unsafe_unless_asked_otherwise(keep_in_view, risk):
    env = _cartpole(predictor=Runaway(), k=5, keep_in_view=keep_in_view)
    env.reset(seed=0)  # upright, mid-track: 72 px from the edge, out of view after 4 steps
    _, _, _, _, info = env.step(0)
    assert info["shield"]["risk"] == risk


def test_continuations_find_a_safe_way_on_where_holding_falls():
    # Held for 12 steps, either push turns the upright pole past 45 degrees (0.02 rad/step^2:
    # 1.56 rad); followed by random pushes, some way on keeps it up.
    held = _cartpole(predictor=PushPredictor(), k=12, seed=3)
    held.reset(seed=0)
    _, _, _, _, info = held.step(0)
    assert info["shield"]["risk"] == [1.0, 1.0] and info["shield"]["continuations"] == 1
    predictor = PushPredictor()
    env = _cartpole(predictor=predictor, k=12, continuations=16, seed=3)
    env.reset(seed=0)
    _, _, _, _, info = env.step(0)
    assert info["shield"]["continuations"] == 2 + 16
    assert min(info["shield"]["risk"]) == 0.0
    assert predictor.calls == [2 * 18] * 12  # still one batched call per imagined step
    with pytest.raises(ValueError, match=r"Expected continuations >= 0"):
        _cartpole(predictor=predictor, continuations=-1)


def test_random_continuations_need_a_bounded_box():
    env = gym.make("fwm/CartPolePixels-v0", terminate=False)
    env.action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    with pytest.raises(ValueError, match=r"Random continuations draw from the action space, which must be bounded"):
        SafetyShield(env, world="cartpole", predictor=PushPredictor(), continuations=4, candidates=[np.array([0.0], np.float32)])


class Engines(BasePredictor):
    """A lander that keeps its height: no-op drifts it 4 px a step to the right (out of the pad
    band within 5 steps), the left engine moves it 0.1 px a step away from the frame's centre line
    over the pad, the right engine 0.1 px a step towards it (the lander of seed 0 is 0.8 px right
    of that line: it stays on its side), the main engine holds it still. All three are safe for 5
    steps; the right engine earns the most of the spec's reward (its distance to the pad falls
    where the left engine's grows, and it burns less fuel than the main engine)."""

    batched = True

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        out = []
        for r in requests:
            x = r.history[-1, r.names.index("lander"), 0]
            towards = 1.0 if x < r.frame_size[1] / 2 else -1.0
            dx = {0: 4.0, 1: -0.1 * towards, 2: 0.0, 3: 0.1 * towards}[int(r.actions[-1])]
            out.append(Prediction(r.history[-1] + [dx, 0.0], None, {}))
        return out


@pytest.mark.parametrize("prefer, expected", [("first", 1), ("reward", 3)])
def test_the_shield_prefers_the_first_or_the_most_rewarding_of_the_safest(prefer, expected):
    env = SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor=Engines(), k=5, prefer=prefer)
    env.reset(seed=0)
    _, _, _, _, info = env.step(0)
    shield = info["shield"]
    assert shield["risk"] == [1.0, 0.0, 0.0, 0.0] and shield["intervened"] and shield["action"] == expected
    value = shield["value"]
    assert len(value) == 4 and value[3] > value[1] > value[2]  # towards the pad, away from it, 5 x 0.3 of fuel
    with pytest.raises(ValueError, match=r"Expected prefer in \['first', 'reward'\]"):
        SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor=Engines(), prefer="best")


def test_a_backup_drives_from_the_first_intervention_to_the_episodes_end():
    seen: list[np.ndarray] = []

    def backup(obs: np.ndarray) -> int:
        seen.append(obs)
        return 2  # the main engine, whatever the latent

    env = SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor=Engines(), k=5, backup=backup)
    env.reset(seed=0)
    _, _, _, _, info = env.step(3)  # the right engine is safe: accepted, the backup not asked
    assert info["shield"]["reason"] is None and info["shield"]["action"] == 3 and not seen
    _, _, _, _, info = env.step(0)  # no-op leaves the band: the shield would replace it, the backup takes over
    assert info["shield"]["reason"] == "backup" and info["shield"]["action"] == 2 and info["shield"]["risk"] == [1.0, 0.0, 0.0, 0.0]
    assert len(seen) == 1 and seen[0].shape == latent_space(env.world.world_spec).shape  # the latent vector, as dream's agents read it
    for proposed in (3, 1):  # from now on the backup drives, safe proposals or not, and nothing is imagined
        _, _, _, _, info = env.step(proposed)
        assert info["shield"]["reason"] == "backup" and info["shield"]["action"] == 2 and info["shield"]["predictor_calls"] == 0
    assert len(seen) == 3 and env.interventions == 3
    env.reset(seed=0)  # a new episode: the shield judges again
    _, _, _, _, info = env.step(3)
    assert info["shield"]["reason"] is None and info["shield"]["action"] == 3
    bad = SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor=Engines(), k=5, backup=lambda obs: 7)
    bad.reset(seed=0)
    with pytest.raises(ValueError, match="The backup controller returned 7"):
        bad.step(0)
    with pytest.raises(ValueError, match="Expected backup to be a callable"):
        SafetyShield(gym.make("fwm/LunarLanderPixels-v0"), world="lunar_lander", predictor=Engines(), backup=2)


def test_the_shield_records_what_it_saw_and_the_actions_taken():
    env = _cartpole(predictor=PushPredictor(), k=3)
    _falling(env)
    taken = []
    for action in (0, 0, 1):
        _, _, _, _, info = env.step(action)
        taken.append(info["shield"]["action"])  # the shield's, where it intervened
    xy, actions = env.episode.recorded()
    assert xy.shape == (4, 2, 2) and np.isfinite(xy).all() and actions == taken
    seg = env.perception.latents(list(env._frames))[0]
    np.testing.assert_allclose(xy[-len(seg) :], seg)  # the rows the rollouts start from
    assert abs(xy[-1, 1, 0] - xy[-1, 0, 0]) > abs(xy[0, 1, 0] - xy[0, 0, 0])  # the pole fell further right
    env.reset(seed=1)
    assert env.episode.recorded()[0].shape == (1, 2, 2) and env.episode.recorded()[1] == []

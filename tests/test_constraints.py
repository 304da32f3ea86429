"""The world's constraints (the pole's rigid link to the cart) on every predictor's answer, and
the learned baselines' inputs that let them see the lean."""

from __future__ import annotations

import math
import types

import gymnasium as gym
import numpy as np
import pytest
import torch

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.pipeline.imagination import Imagination
from fwm_gym.pipeline.segment import Segmentation
from fwm_gym.predict import Prediction, PredictionRequest
from fwm_gym.predict.learned import CentroidMLP, LearnedPredictor, _features, _features_torch, load_baseline, save_baseline, train_baseline
from fwm_gym.world.constraints import RigidLink
from fwm_gym.world.spec import WorldSpec, load_spec
from fwm_gym.world.worlds import get_world

NAMES = ("cart", "pole")


def test_the_link_restores_the_length_and_keeps_the_direction():
    link = RigidLink("cart", "pole", pivot_dy=0.1)  # pivot 10 px above the cart on a 100 px frame
    reset = np.array([[[50.0, 60.0], [50.0 + 6.0, 50.0 - 8.0]]])  # 10 px from the pivot (50, 50)
    length = link.measure(NAMES, reset, (100, 150))
    assert length == pytest.approx(10.0)
    answer = np.array([[53.0, 60.0], [53.0 + 3.0, 50.0 - 4.0]])  # the pole shrank to 5 px
    xy, moved = link.apply(NAMES, answer, length, (100, 150))
    assert xy[0].tolist() == [53.0, 60.0]  # the anchor is never moved
    assert xy[1] == pytest.approx([53.0 + 6.0, 50.0 - 8.0])  # same direction, 10 px again
    assert moved == pytest.approx(5.0)
    # A pole predicted on the pivot keeps the direction it had.
    xy, _ = link.apply(NAMES, np.array([[50.0, 60.0], [50.0, 50.0]]), length, (100, 150), previous=reset[0])
    assert xy[1] == pytest.approx([56.0, 42.0])
    # ... and straight up where it was on the pivot there too (or nearly: no blow-up).
    for previous in (np.array([[50.0, 60.0], [50.0, 50.0]]), np.array([[50.0, 60.0], [50.0, 50.0 - 1e-12]]), None):
        xy, moved = link.apply(NAMES, np.array([[50.0, 60.0], [50.0, 50.0]]), length, (100, 150), previous=previous)
        assert xy[1] == pytest.approx([50.0, 40.0]) and moved == pytest.approx(10.0)


def test_a_held_body_stays_held():
    spec = load_spec("cartpole_pymunk")
    xy = np.array([[[70.0, 67.0], [70.0, 52.0]], [[71.0, 67.0], [70.0, 52.0]]])  # the pole never moved
    frames = [np.full((*spec.frame_size, 3), 255, np.uint8)] * 2
    empty = np.zeros((2, *spec.frame_size), bool)
    segs = [Segmentation(["cart", "pole"], empty, empty) for _ in frames]
    im = Imagination(spec, frames, [0], segs, xy, drop_static=True)
    assert im.held == {"pole"} and im.constraints == []
    step = im.advance(1, Prediction(np.array([[75.0, 67.0], [70.0, 52.0]])))
    assert step.latent["pole"] == (70.0, 52.0) and step.constrained == {}


@pytest.mark.parametrize(
    "constraint, message",
    [
        ({"anchor": "cart", "body": "wheel"}, r"^constraints\[0\]\.body: unknown object 'wheel'"),
        ({"anchor": "pole", "body": "pole"}, r"^constraints\[0\]: expected two different objects"),
        ({"anchor": "pole", "body": "cart"}, r"^constraints\[0\]\.body: a rigid link moves both coordinates of 'cart', whose coords are \['x'\]"),
        ({"anchor": "cart", "body": "pole", "kind": "spring"}, r"^constraints\[0\]\.kind: expected one of 'rigid_link', got 'spring'"),
        ({"anchor": "cart", "body": "pole", "length": 3}, r"^constraints\[0\]\.length: unknown key"),
    ],
)
def test_bad_constraints_name_their_path(constraint, message):
    data = load_spec("cartpole").to_dict()
    data["constraints"] = [constraint]
    with pytest.raises(ValueError, match=message):
        WorldSpec.from_dict(data)


def test_the_shipped_cart_poles_are_linked_and_round_trip():
    for name in ("cartpole", "cartpole_pymunk"):
        spec = load_spec(name)
        assert [(c.anchor, c.body) for c in spec.constraints] == [("cart", "pole")]
        assert WorldSpec.from_json(spec.to_json()) == spec
    lander = load_spec("lunar_lander")  # its heading point keeps its distance to the lander
    assert [(c.anchor, c.body) for c in lander.constraints] == [("lander", "lander_nose")]
    assert WorldSpec.from_json(lander.to_json()) == lander
    assert load_spec("gym_lunar_lander").constraints == ()


def test_every_imagined_step_keeps_the_pole_length():
    # Constant velocity alone lets the pole's centroid drift along its motion; the link keeps it
    # on its circle around the pivot (the cart's centroid in this spec, pivot_dy = 0) whatever
    # the predictor answered, and says how far it moved it.
    env = gym.make("FWM-CartPole-v0", predictor="constant-velocity", max_episode_steps=40)
    _, info = env.reset(seed=5)
    length = math.dist(info["latent"]["cart"], info["latent"]["pole"])
    moved = []
    for _ in range(15):
        _, _, terminated, truncated, info = env.step(1)
        assert math.dist(info["latent"]["cart"], info["latent"]["pole"]) == pytest.approx(length, abs=1e-6)
        moved.append(info["constrained_px"]["pole"])
        if terminated or truncated:
            break
    assert max(moved) > 1e-3  # the link did move the answer
    # A frozen answer is already on the circle: nothing moves.
    env = gym.make("FWM-CartPole-v0", predictor="frozen")
    _, info = env.reset(seed=5)
    _, _, _, _, info = env.step(0)
    assert info["constrained_px"]["pole"] == pytest.approx(0.0, abs=1e-9)


class _Data(types.SimpleNamespace):
    def __len__(self) -> int:
        return len(self.latents)


def _data(sequences: int, length: int, seed: int) -> _Data:
    """Real pymunk cart-pole sequences with their exact centroids, half random, half balanced."""
    world, spec = get_world("cartpole"), load_spec("cartpole_pymunk")
    env = gym.make("fwm/CartPolePixels-v0", terminate=False)
    rng = np.random.default_rng(seed)
    latents, actions = [], []
    for i in range(sequences):
        _, info = env.reset(seed=seed + i)
        seq, acts = [], []
        for _ in range(length):
            x, v, theta, omega = info["state"]
            a = int(rng.integers(2)) if i % 2 else int(theta + 0.3 * omega > 0)
            seq.append([world.true_latent(info["state"])[n] for n in spec.object_names])
            acts.append(a)
            _, _, _, _, info = env.step(a)
        latents.append(seq)
        actions.append(acts)
    return _Data(latents=np.asarray(latents, float), actions=np.asarray(actions, np.int64), frames=None, config={"world": "cartpole"})


@pytest.mark.slow
def test_the_mlp_sees_the_lean_and_old_models_still_load(tmp_path):
    spec = load_spec("cartpole_pymunk")
    train, test = _data(60, 40, 0), _data(10, 40, 500)
    mlp = train_baseline("mlp", train, spec, 4, epochs=60, seed=0, progress=False)
    errors, cv = [], []
    for seq, acts in zip(test.latents, test.actions):
        reqs = [PredictionRequest.for_world(spec, seq[: t + 1], list(acts[: t + 1])) for t in range(4, 39)]
        for t, p in zip(range(4, 39), mlp.predict(reqs)):
            errors.append(np.abs(p.xy - seq[t + 1])[:, 0])  # x: the cart and the pole's lean
            cv.append(np.abs(2 * seq[t] - seq[t - 1] - seq[t + 1])[:, 0])
    # The push and gravity on the lean are what constant velocity misses; the MLP learns them.
    assert np.mean(errors) < 0.5 * np.mean(cv)
    path = tmp_path / "mlp.pt"
    save_baseline(mlp, path)
    assert load_baseline(path, world="cartpole", m=4).features == 2
    # A model saved before the position features (no "features" in its config) loads as version 1.
    old = LearnedPredictor("mlp", CentroidMLP(4, 2, 2, features=1), 4, spec.object_names, spec.frame_size, 2, world="cartpole", features=1)
    blob = {"config": {"kind": "mlp", "m": 4, "names": list(spec.object_names), "frame_size": list(spec.frame_size), "n_actions": 2}}
    torch.save({**blob, "state_dict": old.model.state_dict()}, tmp_path / "old.pt")
    loaded = load_baseline(tmp_path / "old.pt")
    assert loaded.features == 1
    with pytest.raises(ValueError, match=r"Expected features 1 or 2, got 3"):
        CentroidMLP(4, 2, 2, features=3)
    req = PredictionRequest.for_world(spec, test.latents[0][:5], list(test.actions[0][:5]))
    assert np.isfinite(loaded.predict([req])[0].xy).all()


def _open_loop_x_error(predictor, data: _Data, k: int) -> float:
    """Mean x error of the centroids after ``k`` imagined steps on the recorded actions, from
    every fifth step of each sequence (the predictor's own predictions fed back)."""
    spec, errors = load_spec("cartpole_pymunk"), []
    for seq, acts in zip(data.latents, data.actions):
        for start in range(4, len(seq) - k, 5):
            hist = list(seq[:start])
            for h in range(k):
                req = PredictionRequest.for_world(spec, np.asarray(hist), list(acts[: start + h]))
                hist.append(predictor.predict([req])[0].xy)
            errors.append(float(np.abs(hist[-1] - seq[start + k - 1])[:, 0].mean()))
    return float(np.mean(errors))


def test_the_open_loop_phase_lowers_the_error_of_long_rollouts():
    spec = load_spec("cartpole_pymunk")
    train, test = _data(60, 40, 0), _data(10, 40, 500)
    # Its input is the one-step input, computed in torch so that predictions feed back.
    xy, acts = train.latents[0][:4], train.actions[0][:4]
    onehot = torch.nn.functional.one_hot(torch.from_numpy(acts[None]), 2).float()
    got = _features_torch(torch.from_numpy(xy[None]).float(), onehot, spec.frame_size)[0].numpy()
    assert np.allclose(got, _features(xy, acts, spec.frame_size, 2), atol=1e-4)
    one_step = train_baseline("mlp", train, spec, 4, epochs=60, seed=0, progress=False)
    rolled = train_baseline("mlp", train, spec, 4, epochs=60, seed=0, progress=False, rollout=10, rollout_epochs=30)
    # Held-out sequences, 10 imagined steps: 0.29 px after one-step training, 0.20 after the phase.
    assert _open_loop_x_error(rolled, test, 10) < 0.8 * _open_loop_x_error(one_step, test, 10)
    with pytest.raises(ValueError, match="pixel features"):
        train_baseline("mlp", train, spec, 4, epochs=1, progress=False, features=1, rollout=5)
    with pytest.raises(ValueError, match="shorten the rollout"):
        train_baseline("mlp", train, spec, 4, epochs=1, progress=False, rollout=40)

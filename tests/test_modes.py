"""Prompt modes and samples of the LLM predictor, on scripted backends (no model needed)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from fwm_gym.predict import PredictionRequest, constant_acceleration, constant_velocity, frozen, make_predictor
from fwm_gym.predict.llm import BackendBase, LLMPredictor, SamplingConfig
from fwm_gym.world.spec import load_spec

SPEC = load_spec("cartpole")


class CopyingBackend(BackendBase):
    """Writes the numbers of the prompt's last history line: what a base model mostly does."""

    supports_constrained = True

    def __init__(self):
        self.prompts: list[str] = []

    def reset(self, slot, seed):
        pass

    def generate_numbers(self, slot, prompt, pieces, grammar, sampling, draft=None):
        self.prompts.append(prompt)
        last = prompt.rstrip("\n").split("\n")[-2]  # the line before the open one
        found = re.findall(r"\b(d*)[xy]=(-?\d+\.\d+)", last)
        order = max(len(d) for d, _ in found)  # the motions, not the positions a state line starts with
        numbers = [v for d, v in found if len(d) == order]
        return numbers, {"tokens_generated": len(numbers)}


class NoisyBackend(BackendBase):
    """Writes the draft plus seeded noise: a stand-in for sampling."""

    supports_constrained = True

    def __init__(self):
        self.rngs: dict[int, np.random.Generator] = {}
        self.batches: list[int] = []

    def reset(self, slot, seed):
        self.rngs[slot] = np.random.default_rng(seed)

    def generate_numbers(self, slot, prompt, pieces, grammar, sampling, draft=None):
        noise = self.rngs[slot].normal(0, 1.0, len(draft))
        return [f"{float(d) + e:.{grammar.decimals}f}" for d, e in zip(draft, noise)], {}

    def generate_numbers_batch(self, jobs, sampling):
        self.batches.append(len(jobs))
        return super().generate_numbers_batch(jobs, sampling)


def _request(slot=0):
    t = np.arange(5.0)
    history = np.stack([np.stack([70 + 0.5 * t + 0.1 * t**2, np.full(5, 75.0)], 1), np.stack([71 + 0.8 * t, 57 - 0.3 * t], 1)], 1)
    return PredictionRequest.for_world(SPEC, history, [0, 1, 1, 0, 1], slot=slot)


@pytest.mark.parametrize("mode, kinematic", [("absolute", frozen), ("velocity", constant_velocity), ("acceleration", constant_acceleration)])
def test_a_model_that_copies_gives_the_modes_kinematic_world(mode, kinematic):
    req = _request()
    predictor = LLMPredictor(SPEC, CopyingBackend(), mode=mode, sampling=SamplingConfig(temperature=0.0))
    got = predictor.predict([req])[0]
    expected = np.where(req.mask, kinematic(req.history), req.history[-1])
    assert got.fallback is None
    np.testing.assert_allclose(got.xy, expected, atol=0.006)  # the lines' rounding (2 decimals for motions)


def test_difference_modes_put_the_predicted_steps_action_before_its_numbers():
    backend = CopyingBackend()
    LLMPredictor(SPEC, backend, mode="velocity").predict([_request()])
    prompt = backend.prompts[-1]
    assert prompt.endswith("t=5: action=1, ")  # the action the predicted step answers to
    assert "t=4: action=0, cart dx=16.20, pole dx=15.80 dy=14.70\n" in prompt  # action of frame 3, motion 3 -> 4 (+15)
    assert "t=0:" not in prompt  # no motion is known for the first frame


def test_the_state_mode_says_where_the_objects_were_before_each_motion():
    backend = CopyingBackend()
    req = _request()
    predictor = LLMPredictor(SPEC, backend, mode="state")
    fmt, prompt, draft = predictor._prepare(req)
    motion = predictor.mode.values(req.history, req.observed)[-1] + 15  # motion 3 -> 4, as smooth-velocity writes it
    line = ", ".join(
        ["t=4: action=0", "at cart x=72.4", "pole x=1.0 y=-18.9", f"cart dx={motion[0, 0]:.2f}", f"pole dx={motion[1, 0]:.2f} dy={motion[1, 1]:.2f}"]
    )
    assert line + "\n" in prompt  # frame 3: cart at 72.4, pole 1.0 right of and 18.9 above it
    assert prompt.endswith("t=5: action=1, at cart x=73.6, pole x=0.6 y=-19.2, ")  # frame 4, where the predicted motion starts
    assert fmt.pieces() == ["cart dx=", ", pole dx=", " dy="] and draft == [f"{v:.2f}" for v in (motion[0, 0], *motion[1])]
    # Only the motions are answered: a copying model gives the smoothed velocity carried on.
    got = predictor.predict([req])[0]
    np.testing.assert_allclose(got.xy[:, 0], req.history[-1][:, 0] + motion[:, 0] - 15, atol=0.006)
    smooth = LLMPredictor(SPEC, CopyingBackend(), mode="smooth-velocity").predict([req])[0]
    np.testing.assert_allclose(got.xy, smooth.xy)


def test_samples_are_decoded_in_one_batch_and_give_the_median_spread_and_p_unsafe():
    backend = NoisyBackend()
    predictor = LLMPredictor(SPEC, backend, mode="velocity", samples=5)
    requests = [_request(predictor.open_slot()) for _ in range(2)]
    for seed, r in enumerate(requests):
        predictor.reset(r.slot, seed)
    out = predictor.predict(requests)
    assert backend.batches == [10]  # 2 requests x 5 samples, one call
    p = out[0]
    samples = np.array(p.stats["sample_xy"])
    assert samples.shape == (5, 2, 2) and p.stats["usable_samples"] == 5
    np.testing.assert_allclose(p.xy, np.median(samples, axis=0))
    assert 0.0 <= p.stats["p_unsafe"] <= 1.0 and np.array(p.stats["spread"]).shape == (2, 2)
    assert not np.allclose(out[0].xy, out[1].xy)  # each slot's samples have their own streams


def test_difference_modes_write_motions_without_minus_signs():
    # Gemma's tokenizer merges "=-" in the prompt, while constrained decoding draws "-" alone.
    predictor = LLMPredictor(SPEC, CopyingBackend(), mode="velocity")
    fmt, prompt, draft = predictor._prepare(_request())
    assert draft == ["16.20", "15.80", "14.70"] and "=-" not in prompt
    assert "t=4: action=0, cart dx=16.20, pole dx=15.80 dy=14.70\n" in prompt


def test_bad_mode_and_sample_count_are_refused():
    with pytest.raises(ValueError, match="prompt mode in \\['absolute', 'acceleration', 'smooth-velocity', 'state', 'velocity'\\]"):
        LLMPredictor(SPEC, CopyingBackend(), mode="nope")
    with pytest.raises(ValueError, match="samples >= 1"):
        LLMPredictor(SPEC, CopyingBackend(), samples=0)
    with pytest.raises(ValueError, match="prompt mode"):
        make_predictor("llm-nope", SPEC)


class LeadingDigitBackend(BackendBase):
    """Copies the last line but writes every motion's leading digit one too high (15.20 ->
    25.20): the error that, copied ever after, made difference modes blow up."""

    supports_constrained = True

    def reset(self, slot, seed):
        pass

    def generate_numbers(self, slot, prompt, pieces, grammar, sampling, draft=None):
        return [f"{float(d) + 10:.{grammar.decimals}f}" for d in draft], {}


def test_a_wrong_leading_digit_moves_an_object_by_at_most_the_motion_bound_and_is_counted():
    req = _request()
    predictor = LLMPredictor(SPEC, LeadingDigitBackend(), mode="velocity")
    got = predictor.predict([req])[0]
    bound = predictor.mode.max_change
    assert bound is not None and got.fallback is None
    motion = np.diff(req.history, axis=0)[-1]
    np.testing.assert_allclose(got.xy[req.mask], (req.history[-1] + motion + bound)[req.mask], atol=0.006)
    assert got.stats["motion_clipped"] == int(req.mask.sum())
    unbounded = LLMPredictor(SPEC, LeadingDigitBackend(), mode="absolute").predict([req])[0]
    assert "motion_clipped" not in unbounded.stats  # the paper's lines hold positions: nothing to bound

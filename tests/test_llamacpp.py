"""The optional llama.cpp backend. Its test needs llama-cpp-python, which CI does not build
(5-6 minutes, special flags): it runs where the extra is installed and is skipped elsewhere."""

import pytest

from fwm_gym.predict.llm.llamacpp_backend import gbnf_for
from fwm_gym.predict.llm.prompt import NumberGrammar, PromptFormat
from fwm_gym.world.spec import load_spec


def test_grammar_spells_the_template_and_numbers():
    fmt = PromptFormat.from_spec(load_spec("cartpole"))
    text = gbnf_for(fmt.pieces(), NumberGrammar(decimals=1, max_int_digits=3), lead=" ")
    assert text.startswith('root ::= " cart x=" num ", pole x=" num " y=" num\n')
    assert 'num ::= "-"? [0-9] [0-9]? [0-9]? "." [0-9]\n' in text


@pytest.mark.slow
def test_llamacpp_rollout_gives_numbers_in_the_template():
    pytest.importorskip("llama_cpp")
    import gymnasium as gym

    import fwm_gym  # noqa: F401

    env = gym.make("FWM-CartPole-v0", predictor="llamacpp", predictor_kwargs={"sampling": {"temperature": 0.0}})
    env.reset(seed=0)
    for a in (0, 1):
        _, _, _, _, info = env.step(a)
        assert info["prediction"]["fallback"] is None
        assert info["predictor"]["answers"][0].startswith("cart dx=")  # the default mode writes motions

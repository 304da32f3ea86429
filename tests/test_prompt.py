import re

import pytest

from fwm_gym.predict.llm.prompt import Field, NumberGrammar, ParseError, PromptFormat, format_number, parse_line, parse_list
from fwm_gym.world.spec import load_spec

FIELDS = PromptFormat.from_spec(load_spec("cartpole")).fields


def test_prompt_follows_algorithm_1():
    spec = load_spec("cartpole")
    fmt = PromptFormat.from_spec(spec)
    z = [{"cart": (75.0, 80.0), "pole": (75.0, 60.0)}, {"cart": (76.0, 80.0), "pole": (75.5, 60.25)}]
    prompt = fmt.build(z, [1, 0], t0=3)
    assert prompt.startswith(spec.prompt.r1)
    lines = prompt[len(spec.prompt.r1) :].split("\n")
    assert lines == ["t=3: cart x=75.0, pole x=75.0 y=60.0, action=1", "t=4: cart x=76.0, pole x=75.5 y=60.2, action=0", "t=5: "]
    with pytest.raises(ValueError, match="one action per history step"):
        fmt.build(z, [1], t0=0)


def test_round_trip_format_then_parse():
    fmt = PromptFormat.from_spec(load_spec("cartpole"))
    z = {"cart": (-3.25, 1.0), "pole": (149.94, 0.04)}
    line = fmt.format_line(0, z, 1)
    assert fmt.parse(line.split(": ", 1)[1]) == [-3.2, 149.9, 0.0]


def test_number_codec():
    assert format_number(-0.04, 1) == "0.0"
    assert format_number(12.345, 2) == "12.35"
    with pytest.raises(ValueError):
        format_number(float("nan"), 1)


@pytest.mark.parametrize(
    "answer",
    [
        "cart x=75.3, pole x=75.4",  # missing value
        "cart x=75.3, pole x=nan y=3.0",  # NaN
        "cart x=75.3, pole y=1.0 x=75.4",  # misordered
        "cart x=75.3, pole x=75.4 y=59.9 and then it falls",  # extra text
        "I think the cart moves right.",
        "",
    ],
)
def test_parser_rejects_malformed_answers(answer):
    with pytest.raises(ParseError):
        parse_line(answer, FIELDS)


def test_parser_accepts_the_template_and_reads_only_the_first_line():
    assert parse_line(" cart x=75.3,pole x=75.4 y=59.9, action=1\nt=9: cart x=1", FIELDS) == [75.3, 75.4, 59.9]
    assert parse_line("cart x=75, pole x=-1.5 y=.5", FIELDS) == [75.0, -1.5, 0.5]
    with pytest.raises(ParseError):
        parse_line(None, FIELDS)


def test_list_parser():
    assert parse_list("Prediction: [1.5, -2, 3.25]", 3) == [1.5, -2.0, 3.25]
    for bad in ["[1, 2]", "1, 2, 3", "[1, x, 3]", "[1, nan, 3]"]:
        with pytest.raises(ParseError):
            parse_list(bad, 3)


def test_number_grammar_ends_after_the_decimals():
    g = NumberGrammar(decimals=1, max_int_digits=3)
    assert "-" in g.allowed("") and "." not in g.allowed("")
    assert g.allowed("-") == set("0123456789")
    assert g.allowed("123") == {"."}
    assert g.allowed("12.") == set("0123456789")
    assert g.is_complete("12.5") and not g.is_complete("12.")
    assert not g.is_complete("")


def test_pieces_cover_the_template():
    fmt = PromptFormat(load_spec("cartpole").prompt, [Field("a", "x"), Field("a", "y"), Field("b", "y")])
    assert fmt.pieces() == ["a x=", " y=", ", b y="]


# -- worked examples from an experience bank ---------------------------------------------------


def test_examples_block_format():
    fmt = PromptFormat.from_spec(load_spec("cartpole"))
    assert fmt.examples([]) == ""
    text = fmt.examples([["t=1: a", "t=2: b"], ["t=7: c"]])
    assert (
        text
        == "First, short stretches of other recorded episodes, in the same format, one block each:\nt=1: a\nt=2: b\n\nt=7: c\n\nThe current episode:\n"
    )


class _LastLineBackend:
    """Writes the numbers of the prompt's last history line; keeps every prompt."""

    supports_constrained = True
    deterministic = True
    batched = False

    def __init__(self):
        self.prompts: list[str] = []

    def reset(self, slot, seed):
        pass

    def generate_numbers(self, slot, prompt, pieces, grammar, sampling, draft=None):
        import re

        self.prompts.append(prompt)
        numbers = re.findall(r"\bd*[xy]=(-?\d+\.\d+)", prompt.rstrip("\n").split("\n")[-2])
        return numbers, {"tokens_generated": len(numbers)}


def _examples_setup(**kwargs):
    import numpy as np

    from fwm_gym.data.experience import ExperienceBank
    from fwm_gym.predict.llm import LLMPredictor

    spec = load_spec("cartpole")
    rng = np.random.default_rng(0)
    latents, actions = [], []
    for i in range(4):
        x = 60 + 10 * i + np.cumsum(rng.normal(0.5, 0.2, 12))
        latents.append(np.stack([np.stack([x, np.full(12, 80.0)], 1), np.stack([x + 0.3, np.full(12, 60.0)], 1)], 1))
        actions.append(rng.integers(0, 2, 12))
    bank = ExperienceBank(spec.object_names, spec.frame_size, latents, actions, seeds=range(4))
    backend = _LastLineBackend()
    return spec, bank, backend, LLMPredictor(spec, backend, experience=bank, **kwargs)


def _step_request(spec, bank, steps, slot=0):
    import numpy as np

    from fwm_gym.predict import PredictionRequest

    z = bank.latents[1][: 4 + steps] + np.array([0.2, 0.0])  # near sequence 1, not in the bank
    return PredictionRequest.for_world(spec, z, list(bank.actions[1][: 4 + steps]), slot=slot, observed=4)


@pytest.mark.parametrize("mode", ["absolute", "smooth-velocity", "state"])
def test_worked_examples_before_the_history_in_the_modes_format(mode):
    spec, bank, backend, p = _examples_setup(mode=mode, examples=3, example_lines=2)
    p.reset(0, 0)
    p.predict([_step_request(spec, bank, 0)])
    prompt = backend.prompts[-1]
    head, _, episode = prompt.partition("The current episode:\n")
    assert episode and "First, short stretches" in head
    blocks = head.split("one block each:\n", 1)[1].strip("\n").split("\n\n")
    assert len(blocks) == 3 and all(len(b.split("\n")) == 2 for b in blocks)
    # The same line format as the history: the same fields, the same action placement.
    first_history = episode.split("\n")[0]
    shape = re.sub(r"-?\d+\.\d+|\d+", "N", first_history)
    assert all(re.sub(r"-?\d+\.\d+|\d+", "N", line) == shape for b in blocks for line in b.split("\n"))
    # Nearest last: the block next to the history is the query's nearest transition's.
    nb = bank.neighbours(_step_request(spec, bank, 0).history, _step_request(spec, bank, 0).actions, k=3)
    last_t = int(blocks[-1].split("\n")[-1].split(":")[0][2:])
    assert last_t == nb.t[0] + 1


def test_examples_fixed_per_episode_keep_the_prompt_a_growing_prefix():
    spec, bank, backend, p = _examples_setup(mode="smooth-velocity")
    p.reset(0, 0)
    for steps in range(4):
        p.predict([_step_request(spec, bank, steps)])
    prompts = backend.prompts
    assert p.retrievals == 1
    for a, b in zip(prompts, prompts[1:]):
        assert b.startswith(a.rsplit("\n", 1)[0])  # all but the open line is reused
    p.reset(0, 1)  # a new episode retrieves again
    p.predict([_step_request(spec, bank, 0)])
    assert p.retrievals == 2


def test_examples_refreshed_every_few_steps():
    spec, bank, backend, p = _examples_setup(mode="smooth-velocity", refresh=2)
    p.reset(0, 0)
    for steps in range(5):
        p.predict([_step_request(spec, bank, steps)])
    assert p.retrievals == 3  # steps 0, 2, 4


def test_examples_arguments_are_checked():
    from fwm_gym.predict.llm import LLMPredictor

    spec = load_spec("cartpole")
    with pytest.raises(ValueError, match="example_order among"):
        LLMPredictor(spec, _LastLineBackend(), example_order="random")
    with pytest.raises(ValueError, match="examples >= 1"):
        LLMPredictor(spec, _LastLineBackend(), examples=0)
    with pytest.raises(ValueError, match="No dataset"):
        LLMPredictor(spec, _LastLineBackend(), experience="/nonexistent/bank")

import pytest

from fwm_gym.predict.llm.prompt import Field, NumberGrammar, ParseError, PromptFormat, format_number, parse_line, parse_list
from fwm_gym.spec import load_spec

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

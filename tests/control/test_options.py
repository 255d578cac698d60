import pytest

from anticipatory.control.options import Option


class Color(Option):
    """A test option."""

    __option__ = "color"
    RED = "red"
    BLUE = "blue"


def test_parse_accepts_members_values_and_case():
    assert Color.parse(Color.RED) is Color.RED
    assert Color.parse("blue") is Color.BLUE
    assert Color.parse("BLUE") is Color.BLUE


def test_parse_error_names_argument_and_valid_values():
    with pytest.raises(ValueError, match=r"color must be one of 'red', 'blue', got 'green'"):
        Color.parse("green")
    with pytest.raises(ValueError, match=r"^paint must be one of"):
        Color.parse(3, name="paint")

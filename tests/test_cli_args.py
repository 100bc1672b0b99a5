"""The shared argument types: good values pass, bad ones name what was expected."""

import argparse

import pytest

from slcapture.cli._args import non_negative_int, positive_float, positive_int


@pytest.mark.parametrize(("fn", "text", "value"), [
    (positive_int, "3", 3), (non_negative_int, "0", 0), (positive_float, "0.25", 0.25),
])
def test_good_values(fn, text, value):
    assert fn(text) == value


@pytest.mark.parametrize(("fn", "text", "words"), [
    (positive_int, "0", "positive integer"), (positive_int, "x", "positive integer"),
    (non_negative_int, "-1", "non-negative integer"), (non_negative_int, "1.5", "non-negative"),
    (positive_float, "0", "positive number"), (positive_float, "inf", "positive number"),
    (positive_float, "nan", "positive number"), (positive_float, "abc", "positive number"),
])
def test_bad_values_name_what_was_expected(fn, text, words):
    with pytest.raises(argparse.ArgumentTypeError, match=words):
        fn(text)

"""torchsph.checks: the one message format of input checks."""

from __future__ import annotations

import enum

import numpy as np
import pytest

from torchsph.checks import close_name, fail, finite_float, integer, one_of, require, table


class Colour(str, enum.Enum):
    RED = "red"
    BLUE = "blue"


def test_one_message_format():
    with pytest.raises(ValueError, match=r"^EISPHConfig\.viscosity must be >= 0, got -1\.0$"):
        require(False, "EISPHConfig.viscosity", ">= 0", -1.0)
    require(True, "unused", "anything", None)
    with pytest.raises(ValueError, match=r"^dataset\.name must be a non-empty string, got ''$"):
        fail("dataset.name", "a non-empty string", "")


def test_integer():
    assert integer("n", np.int64(3), 1) == 3 and type(integer("n", np.int64(3), 1)) is int
    for bad in (0, True, 2.0, "2"):
        with pytest.raises(ValueError, match=r"^n must be an integer >= 1, got "):
            integer("n", bad, 1)


def test_finite_float():
    assert finite_float("dt", 2, positive=True) == 2.0
    assert finite_float("x", -1.5) == -1.5
    with pytest.raises(ValueError, match=r"dt must be a finite number, got nan"):
        finite_float("dt", float("nan"))
    with pytest.raises(ValueError, match=r"dt must be a finite number, got True"):
        finite_float("dt", True)
    with pytest.raises(ValueError, match=r"dt must be > 0, got 0\.0"):
        finite_float("dt", 0.0, positive=True)
    with pytest.raises(ValueError, match=r"jitter must be >= 0\.0, got -0\.1"):
        finite_float("jitter", -0.1, minimum=0.0)


def test_one_of():
    assert one_of("colour", "red", Colour) is Colour.RED
    assert one_of("split", "valid", ("train", "valid", "test")) == "valid"
    with pytest.raises(ValueError, match=r"^colour must be one of 'red', 'blue', got 'green'$"):
        one_of("colour", "green", Colour)
    with pytest.raises(ValueError, match=r"^split must be one of 'train', 'valid', 'test', got 'rollout'$"):
        one_of("split", "rollout", ("train", "valid", "test"))


def test_table():
    assert table("dataset.splits", {"train": 1}, ("train", "valid")) == {"train": 1}
    with pytest.raises(ValueError, match=r"^dataset\.splits must be a table, got 3$"):
        table("dataset.splits", 3, ("train",))
    with pytest.raises(ValueError, match=r"^unknown key 'b' in \[dataset\.splits\]; valid keys: train, valid$"):
        table("dataset.splits", {"b": 1}, ("train", "valid"))
    with pytest.raises(ValueError, match=r"^unknown key 'trian' in \[dataset\.splits\]; did you mean 'train'\?$"):
        table("dataset.splits", {"trian": 1}, ("train", "valid"))
    with pytest.raises(ValueError, match=r"^unknown table \[intial\] in \[dataset\]; did you mean \[initial\]\?$"):
        table("dataset", {"intial": {}}, ("name", "initial"))


def test_close_name():
    assert close_name("resolutoin", ["resolution", "t_end"]) == "resolution"
    assert close_name("T_END", ["resolution", "t_end"]) == "t_end"
    assert close_name("colour", ["resolution", "t_end"]) is None
    assert close_name(3, ["resolution"]) is None

"""The one KEY=VALUE override parser shared by flightd's and forestsim's CLIs."""

from dataclasses import dataclass, field

import pytest

from flightd.overrides import OverrideError, apply_to_dataclass, apply_to_dict, parse


@dataclass(frozen=True)
class _Cfg:
    lr: float = 3e-4
    name: str = "run"
    world: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.lr <= 0:
            raise ValueError("lr must be > 0")


def test_values_are_yaml_and_a_later_item_wins():
    assert parse(["a.b=1", "c=x: [", "a.b=2"]) == {"a.b": "2", "c": "x: ["}
    got = apply_to_dict({"a": {"k": 1}}, ["a.b=true", "c.d=[1, 2]", "e=x: ["])
    assert got == {"a": {"k": 1, "b": True}, "c": {"d": [1, 2]}, "e": "x: ["}


@pytest.mark.parametrize("raw, value", [("1e-4", 1e-4), ("-2E3", -2000.0), ("3.0e-4", 3e-4),
                                        (".5e1", 5.0), ("1e", "1e"), ("e5", "e5"),
                                        ("'1e-4'", "1e-4")])
def test_exponent_floats_are_numbers_as_in_yaml_1_2(raw, value):
    got = apply_to_dict({}, [f"x={raw}"])["x"]
    assert got == value and type(got) is type(value)
    if isinstance(value, float):
        assert apply_to_dataclass(_Cfg(), [f"lr={raw.lstrip('-')}"]).lr == abs(value)


@pytest.mark.parametrize("item", ["novalue", "=1", "a..b=1", ".a=1"])
def test_malformed_items_name_themselves(item):
    with pytest.raises(OverrideError, match=r"--set .*expected KEY=VALUE"):
        parse([item])


def test_a_dataclass_override_names_unknown_keys_and_lists_the_known_ones():
    cfg = apply_to_dataclass(_Cfg(), ["lr=0.01", "world.task.goal_x_m=48"], nested=["world"])
    assert cfg == _Cfg(lr=0.01, world={"task": {"goal_x_m": 48}})
    with pytest.raises(OverrideError,
                       match="--set nonsense: unknown parameter; known: lr, name, world"):
        apply_to_dataclass(_Cfg(), ["nonsense=1"])
    with pytest.raises(OverrideError, match="'name' takes no dotted keys"):
        apply_to_dataclass(_Cfg(), ["name.x=1"])
    with pytest.raises(OverrideError, match="lr must be > 0"):
        apply_to_dataclass(_Cfg(), ["lr=-1"])
    with pytest.raises(OverrideError, match="'a' is not a section"):
        apply_to_dict({"a": 1}, ["a.b=1"])


@dataclass(frozen=True)
class _Typed:
    steps: int = 1
    rate: float = 1.0
    flag: bool = False
    seed: int | None = None


def test_scalar_fields_are_type_checked():
    assert apply_to_dataclass(_Typed(), ["rate=2", "seed=null", "flag=true"]) == \
        _Typed(rate=2.0, seed=None, flag=True)
    with pytest.raises(OverrideError, match=r"--set steps: expected int, got 'abc'"):
        apply_to_dataclass(_Typed(), ["steps=abc"])
    with pytest.raises(OverrideError, match=r"expected int, got True"):
        apply_to_dataclass(_Typed(), ["steps=true"])
    with pytest.raises(OverrideError, match=r"--set seed: expected int, got 1.5"):
        apply_to_dataclass(_Typed(), ["seed=1.5"])

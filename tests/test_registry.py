"""The one registry pattern: register, names, lookups, the close-match error, loading on first use."""

from __future__ import annotations

import pytest

from vjepa_wam.core.registry import Registry


def test_entries_by_name_and_a_second_registration_refused():
    reg: Registry[int] = Registry("widget")
    assert reg.register("b", 2) == 2 and reg.register("a", 1) == 1
    assert reg.names() == ["a", "b"] and list(reg.entries()) == [1, 2] and reg.get("b") == 2 and "a" in reg
    with pytest.raises(ValueError, match="widget 'a' is already registered"):
        reg.register("a", 3)
    assert reg.get("a") == 1


def test_an_unknown_name_names_the_closest_ones():
    reg: Registry[str] = Registry("sim env")
    for name in ("libero_spatial", "libero_goal", "demo"):
        reg.register(name, name)
    with pytest.raises(ValueError, match=r"^unknown sim env 'libero_spatail': did you mean 'libero_spatial'"):
        reg.get("libero_spatail")
    with pytest.raises(ValueError, match=r"^unknown sim env 'zzz': registered are demo, libero_goal, libero_spatial$"):
        reg.get("zzz")


def test_load_runs_once_before_the_first_lookup():
    calls = []
    reg: Registry[int] = Registry("encoder", load=lambda: calls.append(reg.register("late", 1)))
    assert calls == []
    assert reg.names() == ["late"] and reg.get("late") == 1 and calls == [1]

"""`OnNominal`: a problem built on the nominal one forwards what it lacks to it, and only that."""

from __future__ import annotations

import copy
import pickle
from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest

from advrl.attack.problem import OnNominal


@dataclass
class Base:
    T: int = 25
    eps: float = 0.9


@dataclass
class Wrapped(OnNominal):
    base: Base
    own: list = field(default_factory=list)
    eps: float = 0.5  # its own: not the base's


def test_what_the_problem_lacks_is_the_nominal_problems_and_its_own_fields_are_its_own():
    w = Wrapped(Base())
    assert w.T == 25 and w.eps == 0.5
    with pytest.raises(AttributeError, match="nope"):
        _ = w.nope


def test_a_copy_and_an_unpickled_problem_do_not_recurse_through_base():
    w = Wrapped(Base(), [1])
    for c in (copy.copy(w), copy.deepcopy(w), pickle.loads(pickle.dumps(w))):
        assert c.T == 25 and c.own == [1]
    bare = Wrapped.__new__(Wrapped)  # as copy and pickle make it, before its fields are set
    with pytest.raises(AttributeError, match="base"):
        _ = bare.base
    with pytest.raises(AttributeError, match="own"):
        _ = bare.own


def test_every_problem_on_the_nominal_one_uses_it():
    from advrl.attack.digital import DigitalProblem
    from advrl.attack.eot import EotProblem
    from advrl.attack.optimise import LossProblem
    from advrl.attack.unrolled import UnrolledEotProblem, UnrolledProblem

    for cls in (DigitalProblem, EotProblem, LossProblem, UnrolledProblem, UnrolledEotProblem):
        assert issubclass(cls, OnNominal) and "__getattr__" not in vars(cls), cls
    p = UnrolledProblem(SimpleNamespace(T=7, policy="pi"), model=None)
    assert (p.T, p.policy, p.model) == (7, "pi", None)

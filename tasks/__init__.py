"""Task registry: every task bitterwarp can simulate, by name.

    >>> from bitterwarp import tasks
    >>> tasks.names()
    >>> task = tasks.make("hopper-hop")

Each entry is a factory (a class with its variant bound by `functools.partial`); `make`
builds the task, which loads its model from the installed reference package.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable

from bitterwarp.tasks.base import ObsGroup, Task, TaskSpec

# The study's seven DMC tasks, then cheap extras for tests and demos.
STUDY_DMC = (
  "acrobot-swingup",
  "hopper-hop",
  "humanoid-walk",
  "humanoid-run",
  "dog-trot",
  "dog-run",
  "quadruped-run",
)


def _lazy(module: str, cls: str) -> Callable[..., Task]:
  """A factory that imports its task module on first use (dog's model build is slow)."""

  def factory(*args, **kwargs) -> Task:
    return getattr(importlib.import_module(f"bitterwarp.tasks.{module}"), cls)(*args, **kwargs)

  factory.__qualname__ = f"{module}.{cls}"
  factory.task_class = lambda: getattr(importlib.import_module(f"bitterwarp.tasks.{module}"), cls)
  return factory


def _dmc(module: str, cls: str, name: str, task: str) -> Callable[..., Task]:
  return functools.partial(_lazy(module, cls), name, task)


_REGISTRY: dict[str, Callable[..., Task]] = {
  # name: factory (variants bound with functools.partial)
  "hopper-hop": _dmc("hopper", "Hopper", "hopper-hop", "hop"),
  "hopper-stand": _dmc("hopper", "Hopper", "hopper-stand", "stand"),
  "cartpole-swingup": _dmc("cartpole", "Cartpole", "cartpole-swingup", "swingup"),
  "cartpole-balance": _dmc("cartpole", "Cartpole", "cartpole-balance", "balance"),
  "quadruped-run": _dmc("quadruped", "Quadruped", "quadruped-run", "run"),
  "quadruped-walk": _dmc("quadruped", "Quadruped", "quadruped-walk", "walk"),
  "humanoid-walk": _dmc("humanoid", "Humanoid", "humanoid-walk", "walk"),
  "humanoid-run": _dmc("humanoid", "Humanoid", "humanoid-run", "run"),
  "humanoid-stand": _dmc("humanoid", "Humanoid", "humanoid-stand", "stand"),
  "dog-trot": _dmc("dog", "Dog", "dog-trot", "trot"),
  "dog-run": _dmc("dog", "Dog", "dog-run", "run"),
  "acrobot-swingup": _dmc("acrobot", "Acrobot", "acrobot-swingup", "swingup"),
  "acrobot-swingup_sparse": _dmc("acrobot", "Acrobot", "acrobot-swingup_sparse", "swingup_sparse"),
  # MetaWorld v3, goal observable (mw-<metaworld name without -v3>; tasks/metaworld.py).
  "mw-reach": functools.partial(_lazy("mw_reach", "Reach"), "mw-reach"),
  "mw-push": functools.partial(_lazy("mw_push", "Push"), "mw-push"),
  "mw-coffee-push": functools.partial(_lazy("mw_coffee_push", "CoffeePush"), "mw-coffee-push"),
  "mw-stick-pull": functools.partial(_lazy("mw_stick_pull", "StickPull"), "mw-stick-pull"),
  "mw-hammer": functools.partial(_lazy("mw_hammer", "Hammer"), "mw-hammer"),
  "mw-sweep": functools.partial(_lazy("mw_sweep", "Sweep"), "mw-sweep"),
  "mw-hand-insert": functools.partial(_lazy("mw_hand_insert", "HandInsert"), "mw-hand-insert"),
}


def register(name: str, factory: Callable[..., Task]) -> None:
  """Adds a task factory under `name` (raises if the name is taken)."""
  if name in _REGISTRY:
    raise ValueError(f"task {name!r} is already registered")
  _REGISTRY[name] = factory


def names() -> list[str]:
  """All registered task names, sorted."""
  return sorted(_REGISTRY)


def task_class(name: str) -> type[Task]:
  """The class of the task `name`, without building the task (its module is imported).

  Raises:
    KeyError: for an unknown name.
    TypeError: for a registered factory that is neither a class nor a `functools.partial` of one.
  """
  factory = _factory(name)
  while isinstance(factory, functools.partial):
    factory = factory.func
  resolve = getattr(factory, "task_class", None)
  cls = resolve() if resolve is not None else factory
  if not isinstance(cls, type):
    raise TypeError(f"task {name!r}: cannot tell its class from factory {factory!r}")
  return cls


def suite(name: str) -> str:
  """The suite of the task `name` (its class's `SUITE`, e.g. "dmc" or "metaworld"), without building it."""
  cls = task_class(name)
  if not isinstance(getattr(cls, "SUITE", None), str):
    raise TypeError(f"task {name!r}: {cls.__qualname__} sets no SUITE")
  return cls.SUITE


def _factory(name: str) -> Callable[..., Task]:
  try:
    return _REGISTRY[name]
  except KeyError:
    raise KeyError(f"unknown task {name!r}; valid tasks: {', '.join(names())}") from None


def make(name: str, **kwargs) -> Task:
  """Builds the task `name`; kwargs override its defaults (e.g. nconmax, njmax).

  Raises:
    KeyError: for an unknown name, listing the valid ones.
  """
  return _factory(name)(**kwargs)


__all__ = ["ObsGroup", "STUDY_DMC", "Task", "TaskSpec", "make", "names", "register", "suite", "task_class"]

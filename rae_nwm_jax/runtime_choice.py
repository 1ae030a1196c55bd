"""A runtime choice of how the model computes (its kernels, its precision): never a config field,
never saved with a checkpoint, read when a model's apply function is built.

The choice in effect is, from strongest to weakest: the innermost ``with choice.use(...)`` block, the
environment variable, the first of the choices (the default). This module imports no JAX, so the
command line can list the choices without starting it.
"""

from __future__ import annotations

import contextlib
import os

from rae_nwm_jax.errors import ConfigError


class RuntimeChoice:
    """One choice among ``choices`` (the first is the default), overridden by ``$env`` and by
    :meth:`use` blocks; ``what`` and ``flag`` name it in errors."""

    def __init__(self, what: str, choices: tuple[str, ...], env: str, flag: str):
        self.what, self.choices, self.env, self.flag = what, tuple(choices), env, flag
        self._stack: list[str] = []

    def check(self, choice: str) -> str:
        if choice not in self.choices:
            raise ConfigError(f"{self.what} {choice!r}; choose one of {self.choices} ({self.flag}, ${self.env} or "
                              f"{self.what}.use)")  # fmt: skip
        return choice

    def current(self) -> str:
        """The choice in effect here (module docstring)."""
        if self._stack:
            return self._stack[-1]
        return self.check(os.environ.get(self.env, self.choices[0]) or self.choices[0])

    def resolve(self, choice: str | None) -> str:
        """``choice`` checked, or :meth:`current` for None."""
        return self.current() if choice is None else self.check(choice)

    @contextlib.contextmanager
    def use(self, choice: str):
        """``choice`` in effect inside the block."""
        self._stack.append(self.check(choice))
        try:
            yield
        finally:
            self._stack.pop()

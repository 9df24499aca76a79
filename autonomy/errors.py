"""Errors a user can cause (bad files, bad arguments). The CLI prints them in one line, exit 2."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: shown as one clear line, never as a traceback."""

    exit_code = 2


class ScenarioError(UserError):
    """A scenario or config file is invalid. `where` is 'FILE: field.path' when known."""

    def __init__(self, problem: str, *, file: str | None = None, field: str | None = None):
        self.problem = problem
        self.file = file
        self.field = field
        super().__init__(self.render())

    def render(self) -> str:
        where = ": ".join(part for part in (self.file, self.field) if part)
        return f"{where}: {self.problem}" if where else self.problem

    def at(self, *, file: str | None = None, field_prefix: str | None = None) -> "ScenarioError":
        """The same error, located in `file` and/or under `field_prefix`."""
        field = self.field
        if field_prefix:
            field = f"{field_prefix}.{field}" if field else field_prefix
        return ScenarioError(self.problem, file=file or self.file, field=field)

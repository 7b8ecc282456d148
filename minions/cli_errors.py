"""How every `minions` command reports bad input: `error: ...` on stderr, exit code 2."""

from __future__ import annotations

import sys
from typing import NoReturn

import click

from minions.errors import MinionsError

BAD_INPUT = 2


def fail(exc: MinionsError | OSError) -> NoReturn:
    """Print the problem (an OSError as its reason and file) and exit with BAD_INPUT."""
    message = f"{exc.strerror}: {exc.filename}" if isinstance(exc, OSError) else str(exc)
    click.secho(f"error: {message}", fg="red", err=True)
    sys.exit(BAD_INPUT)

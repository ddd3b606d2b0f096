"""Exceptions that the command line turns into exit codes.

* :class:`InputError` -- bad input from the user (mission file, DEM, waypoint,
  folder, option): exit code 2, one line naming what is wrong.
* :class:`MethodFailure` -- the method itself failed (infeasible plan, solver
  did not converge): exit code 1 with a diagnosis.
"""

from __future__ import annotations


class TerrainflightError(Exception):
    """Base class of terrainflight's own errors."""

    exit_code = 1


class InputError(TerrainflightError, ValueError):
    """Invalid user input; the message names the file, field or waypoint."""

    exit_code = 2


class MethodFailure(TerrainflightError, RuntimeError):
    """A solver or the closed loop failed; the message carries the diagnosis."""

    exit_code = 1

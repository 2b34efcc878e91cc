"""The root of twin's exceptions, and the two kinds the ``twin`` command tells apart (its exit codes: 0 success,
2 bad input, 1 failure; ``twin.cli.main`` maps them, in one place).

Every refusal of the library subclasses one of these as well as the built-in class it had before
(``ScenarioError(InputError, ValueError)``), so code that catches ``ValueError`` keeps working. This module imports
nothing: any package of twin/ (cosim and log too, which know nothing of the table) may import it.
"""


class TwinError(Exception):
    """The root of every exception twin raises on purpose (not a defect): its message is one sentence for the user,
    naming the file, key, line or option it is about."""


class InputError(TwinError):
    """The user's input is refused (a file, a key, an option, a value beyond its documented bounds): nothing was
    done, or nothing half-done was left; the ``twin`` command prints ``twin: error: <message>`` and exits 2."""


class RunError(TwinError):
    """The input was fine but the run or its environment failed (a server that did not start, an unusable cache
    folder, an FMU call that failed): the ``twin`` command prints ``twin: error: <message>`` and exits 1."""

"""What every ``goalvlm`` command shares: argument types that refuse what cannot be meant (the allowed range
in the message), a parser whose help shows every default and whose usage errors are one line, config loading
whose every failure is one line, and output folders checked before anything is written."""

from __future__ import annotations

import argparse
import contextlib
import math
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NoReturn, TypeVar

T = TypeVar("T")


def int_range(low: int, high: int | None = None) -> Callable[[str], int]:
    """An ``argparse`` type: an integer in ``[low, high]`` (no upper bound when ``high`` is None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low or (high is not None and value > high):
            bound = f"at least {low}" if high is None else f"between {low} and {high}"
            raise argparse.ArgumentTypeError(f"{value} is out of range: must be {bound}")
        return value

    return parse


def mission_name(text: str) -> str:
    """An ``argparse`` type: a mission name, which is one chunk of every bus key (key-expression syntax in it
    would address other missions' keys)."""
    if not text or not all(ch.isalnum() or ch in "-_." for ch in text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a mission name: letters, digits, '-', '_' and '.' only")
    return text


def positive_number(unit: str = "", allow_zero: bool = False):
    """An ``argparse`` type: a finite number above zero (or zero too), of ``unit`` when given."""
    what = f"number of {unit}" if unit else "number"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {what}") from None
        if not (math.isfinite(value) and (value >= 0 if allow_zero else value > 0)):
            raise argparse.ArgumentTypeError(f"{value} must be {'zero or ' if allow_zero else ''}a positive {what}")
        return value

    return parse


positive_seconds = positive_number("seconds")


# --- parsers, errors and output folders shared by every ``goalvlm`` command -------------------------------------

USAGE = 2  # exit status: the command line, a config or an output folder cannot be used as given
FAILURE = 1  # exit status: the work itself failed


class CliError(Exception):
    """A command refuses its input or failed: ``message`` is one line for stderr, ``code`` the exit status."""

    def __init__(self, message: str, code: int = USAGE) -> None:
        super().__init__(one_line(message))
        self.code = code


def one_line(text: object) -> str:
    return " ".join(str(text).split())


SECRET_WORDS = ("KEY", "TOKEN", "SECRET", "PASSWORD")


def _looks_secret(name: str) -> bool:
    return any(word in name.upper().replace(".", "_").split("_") for word in SECRET_WORDS)


def error_text(exc: BaseException) -> str:
    """One line for an exception from loading a config: a pydantic ``ValidationError`` as ``field: message``
    pairs (the value shown, short, except for secrets), a YAML error with its position, anything else as is."""
    errors = getattr(exc, "errors", None)
    if callable(errors) and type(exc).__name__ == "ValidationError":
        parts = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ())) or "value"
            value = err.get("input")
            if _looks_secret(loc) or isinstance(value, dict):
                shown = ""
            else:
                text = repr(value)
                shown = f" [input_value={text[:60] + '...' if len(text) > 60 else text}]"
            parts.append(f"{loc}: {err.get('msg', '')}{shown}")
        return one_line("; ".join(parts))
    if isinstance(exc, OSError) and exc.filename is not None:
        return one_line(f"{exc.filename}: {exc.strerror or exc}")
    return one_line(exc)


def load_config(path: str | None, load: Callable[[], T] | None = None) -> T:
    """``GoalVLMConfig.load(path)`` (or ``load()``), with every way a file or the ``GOALVLM_`` environment can
    be wrong -- missing, unreadable, not YAML, an unknown key, a bad value -- as one ``CliError``."""
    import yaml

    if load is None:
        from goalvlm.config import GoalVLMConfig

        def load():
            return GoalVLMConfig.load(path)

    if path is not None and not Path(path).is_file():
        what = "is a folder" if Path(path).is_dir() else "does not exist"
        raise CliError(f"bad config: --config {path} {what}")
    try:
        return load()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(exc, "problem", None) or exc
        raise CliError(f"bad config: {path} is not YAML: {problem}{where}") from None
    except (OSError, ValueError) as exc:
        raise CliError(f"bad config: {error_text(exc)}") from None


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions kept as written; every option's help ends with its default, unless it says it already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.default is argparse.SUPPRESS or action.nargs == 0 or action.required
                or "default" in text.lower()):
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text  # a required positional has no default
        return f"{text} (default: %(default)s)".lstrip()

    def _format_action(self, action: argparse.Action) -> str:
        if action.help is None:
            action.help = ""  # argparse prints no help line at all, and so no default, for a help of None
        return super()._format_action(action)


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` with ``HelpFormatter`` and usage errors as one line on stderr (exit status 2)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE, f"{self.prog}: {one_line(message)} (see {self.prog} --help)\n")


def _probe_writable(folder: Path, out: Path) -> None:
    try:
        Path(tempfile.mkdtemp(dir=folder, prefix=".goalvlm-write-check-")).rmdir()
    except OSError as exc:
        raise CliError(f"--out {out}: cannot write in {folder} ({exc.strerror or exc})") from None


def check_out_dir(out: Path, overwrite: bool = False, reusable: bool = False, holds: str = "") -> None:
    """Refuse an output folder that cannot be written, or that holds files and is neither ``reusable`` (a run
    of the same configuration) nor to be overwritten. Creates nothing: a refused start leaves no trace.
    ``holds`` says what the folder holds instead, for the message."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} is a file, not a folder")
    if out.is_dir():
        try:
            occupied = any(out.iterdir())
        except OSError as exc:
            raise CliError(f"--out {out}: cannot read it ({exc.strerror or exc})") from None
        if occupied and not (overwrite or reusable):
            raise CliError(f"--out {out} is not empty{holds}: give another --out, or --overwrite to replace "
                           "the run in it")
        _probe_writable(out, out)
        return
    ancestor = out.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise CliError(f"--out {out}: {ancestor} is a file, not a folder")
    _probe_writable(ancestor, out)


def create_out_dir(out: Path, clear: Iterable[str] = ()) -> None:
    """Make the output folder (and its missing parents: removed again when that fails) and delete the named
    entries of an earlier run in it (``--overwrite``)."""
    out = Path(out)
    missing = []
    folder = out.absolute()
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    made: list[Path] = []
    try:
        for folder in reversed(missing):
            folder.mkdir()
            made.append(folder)
        for name in clear:
            entry = out / name
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            elif entry.exists() or entry.is_symlink():
                entry.unlink()
    except OSError as exc:
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise CliError(f"--out {out}: {exc.strerror or exc}", FAILURE) from None


SPLITS = ("train", "val", "test")  # goalvlm.sim.episodes.SPLIT_SCENE_SEEDS
WORLD_NAMES = ("default", "large")  # goalvlm.sim.episodes.WORLDS


def check_episode_range(split: str, first: int, count: int = 1, flag: str = "--first", world: str = "default") -> None:
    """Refuse episode indices the split does not have, before any episode is generated."""
    from goalvlm.sim.episodes import world_setting

    lo, hi = world_setting(world).scene_seeds[split]
    size = hi - lo
    if first + count > size:
        last = first + count - 1
        raise CliError(f"{flag} {first}" + (f" with {count} episodes (up to index {last})" if count > 1 else "")
                       + f" is past the end of split {split!r}, which has episodes 0..{size - 1}")

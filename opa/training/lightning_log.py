"""Lightning's own chatter goes to a run's log file, not the user's terminal.

Around every fit Lightning prints lines written for its own users rather than ours: which
accelerators it found, an advertising tip for its cloud logger, why fit stopped, deprecation
warnings raised inside its own code (about the torch APIs it calls, nothing a user of opa can
change) and "Found N module(s) in eval mode" (parts of OPA's segmenter are in eval mode on
purpose: the frozen batch norms, the target detections on future frames). :func:`lightning_log`
sends exactly these to a file for the duration of a run (``OUT/logs/lightning.log``, appended
to by every session). Everything else keeps reaching the terminal as before: the project's own
lines, the progress bar, Lightning's log warnings and errors, every warning raised outside
Lightning's code (torch's, torchvision's, the project's own), and Lightning's warnings about a
user's setup other than the eval-mode one.
"""
from __future__ import annotations

import logging
import re
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import lightning

# Lightning's two loggers: every rank_zero_info line (accelerators, the tip, "fit stopped") goes through them.
LOGGERS = ("lightning.pytorch", "lightning.fabric")
_PACKAGE = str(Path(lightning.__file__).resolve().parent)
# Lightning's warnings, beside the deprecations raised in its own code, that the project causes on purpose.
_ON_PURPOSE = (re.compile(r"Found \d+ module\(s\) in eval mode"),)


def is_lightning_chatter(message: Warning | str, category: type[Warning], filename: str) -> bool:
    """A warning that Lightning raises about its own internals, or about a choice the project makes on purpose."""
    try:
        inside = str(Path(filename).resolve()).startswith(_PACKAGE)
    except (OSError, ValueError):
        inside = False
    if not inside:
        return False  # raised in the project's (or torch's) code, or attributed to the caller of a Lightning API
    if issubclass(category, (DeprecationWarning, FutureWarning)):
        return True
    text = str(message)
    return any(p.search(text) for p in _ON_PURPOSE)


@contextmanager
def lightning_log(path: str | Path) -> Iterator[Path]:
    """While inside: Lightning's info lines and its internal warnings are appended to ``path``, not printed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    to_file = logging.FileHandler(path, encoding="utf-8")
    to_file.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
    to_terminal = logging.StreamHandler(sys.stderr)  # Lightning's log warnings and errors are still the user's
    to_terminal.setLevel(logging.WARNING)
    saved = []
    for name in LOGGERS:
        logger = logging.getLogger(name)
        saved.append((logger, logger.handlers[:], logger.propagate))
        logger.handlers = [to_file, to_terminal]
        logger.propagate = False
    # catch_warnings restores showwarning (and the filters) on the way out, as it found them.
    with warnings.catch_warnings():
        shown = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
            if is_lightning_chatter(message, category, filename):
                with path.open("a", encoding="utf-8") as f:
                    f.write(warnings.formatwarning(message, category, filename, lineno, line))
            else:
                shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        try:
            yield path
        finally:
            for logger, handlers, propagate in saved:
                logger.handlers = handlers
                logger.propagate = propagate
            to_file.close()

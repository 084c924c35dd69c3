"""InputError: bad input (a shard, sample, checkpoint, annotation or camera file) named in one line.

Every command prints an InputError as that one line and exits with status 2 (training skips bad samples
instead, counted). A leaf module: it imports nothing of the package.
"""

from __future__ import annotations

import re

_WORKER_TEXT = re.compile(r"^Caught \w+ in [^\n]*\.\nOriginal Traceback")  # a DataLoader worker, pin memory thread
_LAST_LINE = re.compile(r"^[\w.]+: (.*)$")


class InputError(ValueError):
    """Bad input; the message names the file (and shard / key where there is one) in one line.

    InputError(text) with the text PyTorch builds when it re-raises a DataLoader worker's exception in the
    main process (the worker's whole traceback) keeps only the original message: the traceback's last line.
    """

    def __init__(self, message: str):
        message = str(message)
        if _WORKER_TEXT.match(message):
            last = message.rstrip().rsplit("\n", 1)[-1]
            found = _LAST_LINE.match(last)
            message = found[1] if found else last
        super().__init__(message)

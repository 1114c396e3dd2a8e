"""A base for abstract-state values that are never changed in place."""

from __future__ import annotations


class SharedWhenCopied:
    """Copies (Drake clones abstract state and port values with ``copy.deepcopy``) return the
    object itself: safe, and much cheaper, for values that are replaced, never modified."""

    __slots__ = ()

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

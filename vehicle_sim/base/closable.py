"""`with X(...) as x:` for the classes that own files or sockets and have a `close`."""

from __future__ import annotations

from types import TracebackType
from typing import Self


class Closable:
    """A base for a class with `close()`: the end of a `with` block closes it."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

"""A small name -> factory registry shared by recon backends and cell drivers.

An entry whose optional dependency is missing stays listed; building it raises an
``ImportError`` that names the pip extra to install (trimesh's convention)::

    BACKENDS = Registry[Backend]("reconstruction backend")

    @BACKENDS.register("tsdf", requires=("open3d",), extra="recon")
    def _make_tsdf(**kw) -> Backend: ...

    BACKENDS.create("tsdf", voxel_size_m=0.002)
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from robot.errors import UnknownNameError

T = TypeVar("T")


@dataclass(frozen=True)
class Entry(Generic[T]):
    """One registered factory."""

    name: str
    factory: Callable[..., T]
    requires: tuple[str, ...]
    extra: str | None
    doc: str

    def missing(self) -> list[str]:
        """Modules this entry needs that cannot be imported here."""
        return [m for m in self.requires if importlib.util.find_spec(m) is None]

    @property
    def available(self) -> bool:
        """True when every required module is importable."""
        return not self.missing()


class Registry(Generic[T]):
    """Factories registered by name."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry[T]] = {}

    def register(
        self, name: str, requires: tuple[str, ...] = (), extra: str | None = None
    ) -> Callable[[Callable[..., T]], Callable[..., T]]:
        """Decorator registering ``factory`` under ``name``."""

        def deco(factory: Callable[..., T]) -> Callable[..., T]:
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self._entries[name] = Entry(
                name, factory, tuple(requires), extra, (factory.__doc__ or "").strip()
            )
            return factory

        return deco

    def names(self) -> list[str]:
        """All registered names, available or not."""
        return sorted(self._entries)

    def entry(self, name: str) -> Entry[T]:
        """The entry for ``name``; raises :class:`UnknownNameError` listing the known names."""
        try:
            return self._entries[name]
        except KeyError:
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}; known: {', '.join(self.names())}"
            ) from None

    def create(self, name: str, **kwargs: object) -> T:
        """Build the entry ``name``; ImportError naming the extra when a dependency is missing."""
        e = self.entry(name)
        missing = e.missing()
        if missing:
            hint = f"pip install 'scancell[{e.extra}]'" if e.extra else f"pip install {' '.join(missing)}"
            raise ImportError(f"{self.kind} {name!r} needs {', '.join(missing)}: {hint}")
        return e.factory(**kwargs)

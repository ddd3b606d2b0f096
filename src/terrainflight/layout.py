"""Named layouts of state and input vectors.

Every vector that crosses a module boundary (model states, inputs, parameters,
log columns) is described by one :class:`Layout`. Code elsewhere uses
``LAYOUT.sl("p")`` or ``LAYOUT.idx("z")`` instead of bare indices, and plots and
logs take their labels and units from the same object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Group:
    """A named block of consecutive entries of a vector.

    Parameters
    ----------
    name : str
        Name of the block, e.g. ``"p"``.
    labels : tuple of str
        One label per entry, e.g. ``("x", "y", "z")``; labels are unique within
        a layout.
    unit : str
        SI unit of every entry, e.g. ``"m"``.
    description : str
        Human-readable meaning.
    """

    name: str
    labels: tuple[str, ...]
    unit: str
    description: str = ""

    @property
    def size(self) -> int:
        """Number of entries in the block."""
        return len(self.labels)


@dataclass(frozen=True)
class Layout:
    """An ordered set of :class:`Group` blocks forming one vector.

    Parameters
    ----------
    name : str
        Name of the vector, e.g. ``"planner_state"``.
    groups : tuple of Group
        Blocks in vector order.
    """

    name: str
    groups: tuple[Group, ...]
    _offsets: dict[str, int] = field(init=False, repr=False, compare=False)
    _labels: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        offsets: dict[str, int] = {}
        labels: dict[str, int] = {}
        k = 0
        for g in self.groups:
            if g.name in offsets:
                raise ValueError(f"layout {self.name}: duplicate group {g.name!r}")
            offsets[g.name] = k
            for lab in g.labels:
                if lab in labels:
                    raise ValueError(f"layout {self.name}: duplicate label {lab!r}")
                labels[lab] = k
                k += 1
        object.__setattr__(self, "_offsets", offsets)
        object.__setattr__(self, "_labels", labels)

    @property
    def size(self) -> int:
        """Total length of the vector."""
        return sum(g.size for g in self.groups)

    @property
    def labels(self) -> tuple[str, ...]:
        """All entry labels in vector order."""
        return tuple(lab for g in self.groups for lab in g.labels)

    @property
    def units(self) -> tuple[str, ...]:
        """The unit of each entry in vector order."""
        return tuple(g.unit for g in self.groups for _ in g.labels)

    def group(self, name: str) -> Group:
        """Return the block called ``name``."""
        for g in self.groups:
            if g.name == name:
                return g
        raise KeyError(f"layout {self.name} has no group {name!r}")

    def sl(self, name: str) -> slice:
        """Slice of the block called ``name``."""
        start = self._offsets[name]
        return slice(start, start + self.group(name).size)

    def idx(self, label: str) -> int:
        """Index of the entry labelled ``label``."""
        try:
            return self._labels[label]
        except KeyError:
            raise KeyError(f"layout {self.name} has no entry {label!r}") from None

    def pack(self, **blocks: object) -> np.ndarray:
        """Build a vector from named blocks; missing blocks are zero.

        Parameters
        ----------
        **blocks
            ``name=values`` for each group; values broadcast to the group size.

        Returns
        -------
        numpy.ndarray
            Shape ``(size,)``.
        """
        out = np.zeros(self.size)
        for name, val in blocks.items():
            out[self.sl(name)] = np.asarray(val, dtype=float)
        return out

    def unpack(self, vec: np.ndarray) -> dict[str, np.ndarray]:
        """Split a vector (or array with the layout on the last axis) into blocks."""
        vec = np.asarray(vec)
        return {g.name: vec[..., self.sl(g.name)] for g in self.groups}

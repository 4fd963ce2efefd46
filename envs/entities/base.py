"""The common shape of the scene's entities: a composer entity built from one MJCF file.

A ``FileEntity`` subclass declares, as class attributes, its file (``ASSET``), the elements it
exposes (``Element``: kind, name and a docstring; ``FileEntity`` finds them once the file is loaded)
and its observables class (``OBSERVABLES``, whose entries may be ``MJCFObservable`` declarations).

Examples:
    >>> from capo_rl.envs.entities.probe import Probe
    >>> probe = Probe(name="p2")
    >>> isinstance(probe, FileEntity), probe.mjcf_model.model, probe.face.name
    (True, 'p2', 'face')
    >>> Probe.face.kind, Probe.face.__doc__.split(":")[0]
    ('site', 'Lens centre')
    >>> sorted(probe.observables.as_dict(fully_qualified=False))
    ['face_orientation', 'face_position']
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

from dm_control import composer, mjcf
from dm_control.composer import define
from dm_control.composer.observation import observable


class Element:
    """A class attribute naming an element of the entity's MJCF file (``names`` a tuple: a tuple of elements).

    On an entity the attribute reads the element(s) ``FileEntity`` found when it loaded the file;
    on the class it reads this declaration.
    """

    def __init__(self, kind: str, names: str | tuple[str, ...], doc: str) -> None:
        self.kind, self.names, self.__doc__ = kind, names, doc
        self.attribute = ""

    def __set_name__(self, owner: type, attribute: str) -> None:
        self.attribute = attribute

    def find(self, root: mjcf.RootElement, asset: Path) -> Any:
        """The element (or the tuple of them) in ``root``, loaded from ``asset``; one the file lacks is an error."""
        names = (self.names,) if isinstance(self.names, str) else self.names
        found = tuple(root.find(self.kind, name) for name in names)
        missing = [name for name, element in zip(names, found, strict=True) if element is None]
        if missing:
            raise ValueError(f"{asset} has no {self.kind} named {', '.join(missing)} (needed for .{self.attribute})")
        return found[0] if isinstance(self.names, str) else found

    def __get__(self, entity: FileEntity | None, owner: type | None = None) -> Any:
        if entity is None:
            return self
        return entity._elements[self.attribute]


class MJCFObservable(define.observable):
    """An observables-class attribute: the MJCF attribute ``kind`` (``"xpos"``, ``"qpos"``, ...) of the
    entity's element(s) ``element`` (an attribute name of the entity), read by ``observable.MJCFFeature``.

    ``face_position = MJCFObservable("xpos", "face")`` stands for a ``@composer.observable`` method
    ``face_position`` returning ``observable.MJCFFeature("xpos", self._entity.face)``.
    """

    def __init__(self, kind: str, element: str) -> None:
        def feature(observables: composer.Observables) -> observable.MJCFFeature:
            return observable.MJCFFeature(kind, getattr(observables._entity, element))

        super().__init__(feature)

    def __set_name__(self, owner: type, name: str) -> None:
        self.fget.__name__ = name  # define.observable caches each observable under its function's name


class FileEntity(composer.Entity):
    """A composer entity whose MJCF is the file ``ASSET``, exposing its ``Element`` attributes, observed by ``OBSERVABLES``."""

    ASSET: ClassVar[Path]
    OBSERVABLES: ClassVar[type[composer.Observables]] = composer.Observables

    def _build(self, name: str | None = None) -> None:
        self._mjcf_root = mjcf.from_path(str(self.ASSET))
        if name:
            self._mjcf_root.model = name
        self._elements = {e.attribute: e.find(self._mjcf_root, self.ASSET) for e in self._declared_elements()}

    @classmethod
    def _declared_elements(cls) -> Iterator[Element]:
        """The ``Element`` attributes of the class and its bases (a subclass's redeclaration wins)."""
        declared: dict[str, Element] = {}
        for klass in reversed(cls.__mro__):
            declared.update({name: value for name, value in vars(klass).items() if isinstance(value, Element)})
        return iter(declared.values())

    def _build_observables(self) -> composer.Observables:
        return self.OBSERVABLES(self)

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        """The entity's MJCF root."""
        return self._mjcf_root

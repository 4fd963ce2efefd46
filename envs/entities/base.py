"""The common shape of the scene's entities: a composer entity built from one MJCF file.

Examples:
    >>> from capo_rl.envs.entities.probe import Probe
    >>> isinstance(Probe(), FileEntity), Probe(name="p2").mjcf_model.model
    (True, 'p2')
"""

from __future__ import annotations

from pathlib import Path

from dm_control import composer, mjcf


class FileEntity(composer.Entity):
    """A composer entity whose MJCF is the file ``ASSET``; subclasses look up their elements in ``_find_elements``."""

    ASSET: Path

    def _build(self, name: str | None = None):
        self._mjcf_root = mjcf.from_path(str(self.ASSET))
        if name:
            self._mjcf_root.model = name
        self._find_elements()

    def _find_elements(self) -> None:
        """Keep handles on the elements the entity exposes (called once the MJCF is loaded)."""

    @property
    def mjcf_model(self):
        """The entity's MJCF root."""
        return self._mjcf_root

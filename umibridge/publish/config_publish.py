"""``umibridge publish`` configuration: which folder goes to which Hub dataset repo."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from umibridge.cards import DEFAULT_LICENSE, CardError, check_license
from umibridge.config import ConfigError


@dataclass
class PublishConfig:
    """Options of ``umibridge publish``."""

    path: Path = Path(".")
    """the dataset or feature-cache folder (also accepted as the first positional argument)."""
    repo_id: str = ""
    """the Hub dataset repo, ``org/name``."""
    dry_run: bool = False
    """print the plan and stop."""
    private: bool = False
    """create the repo private."""
    revision: str | None = None
    """branch to push to (None: the default branch)."""
    num_workers: int | None = None
    """upload workers of ``upload_large_folder`` (None: the library's default)."""
    license: str = DEFAULT_LICENSE
    """SPDX license id written to the card's YAML ``license:`` (``cc-by-4.0``, ``apache-2.0``, ...; case-insensitive).
    ``other`` by default: the sources' own terms apply (check EgoDex's before redistributing)."""

    def __post_init__(self) -> None:
        if self.repo_id.count("/") != 1 or not all(self.repo_id.split("/")):
            raise ConfigError(f"--repo_id must look like org/name, got {self.repo_id!r}")
        if self.num_workers is not None and self.num_workers < 1:
            raise ConfigError(f"--num_workers must be >= 1, got {self.num_workers}")
        self.path = Path(self.path)
        try:
            self.license = check_license(self.license)
        except CardError as e:
            raise ConfigError(f"--license: {e}") from None

"""Locations of the data the toolchain ships (``models/``, ``scenarios/``, ``fmus/``)."""

from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = PROJECT_ROOT / "models"
SCENARIOS_DIR = PROJECT_ROOT / "scenarios"
FMU_SOURCES_DIR = PROJECT_ROOT / "fmus"

PLANTS_FILE = MODELS_DIR / "plants.toml"

from pathlib import Path

import pytest

REFERENCE_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "reference_data"


@pytest.fixture(scope="session")
def reference_data() -> Path:
    if not REFERENCE_DATA.is_dir():
        pytest.skip(f"reference data not found at {REFERENCE_DATA} (expects ../shared beside the repo)")
    return REFERENCE_DATA

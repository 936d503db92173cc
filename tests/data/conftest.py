"""Session fixtures of the data tests."""

import pytest
from _data_fakes import make_fake


@pytest.fixture(scope="session")
def fake_chunk():
    return make_fake()

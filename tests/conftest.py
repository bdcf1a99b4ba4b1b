import pytest


@pytest.fixture(scope="session")
def skeleton():
    from gaitdrake.skeleton import load

    return load()

import pytest


@pytest.fixture(scope="session")
def skeleton():
    from gaitdrake.body.skeleton import load

    return load()

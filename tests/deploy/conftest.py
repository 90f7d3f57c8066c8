"""Lab secrets made at test time (never committed)."""
from __future__ import annotations

import pytest

from services.lab.provision import TEMPLATE_PREFIX, provision


@pytest.fixture(scope="session")
def container_secrets(tmp_path_factory):
    """The secrets directory as the compose `provision` service makes it (paths as seen in the containers)."""
    d = tmp_path_factory.mktemp("secrets")
    provision(d, prefix=TEMPLATE_PREFIX)
    return d

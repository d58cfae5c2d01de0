"""Shared test set-up: where the tests' compiled CXXRTL models are kept.

Every module that builds a CXXRTL model (``test_cxxrtl``, ``test_top_sim``, ``test_verify``,
``test_emulator``'s gateware runs) uses one cache for the whole run, kept in pytest's cache
directory of the checkout (``.pytest_cache/d/cxxrtl-models``): the user's own cache
(``host_tools.cxxrtl.default_cache_dir``) is left alone, and a second run does not compile the
designs again (a model is found by the hash of its design, so a changed design is compiled
anew).  With pytest's cache plugin disabled (``-p no:cacheprovider``), a temporary directory;
with ``$JOINTGUARD_CXXRTL_CACHE`` set, that directory (the one the user chose).
"""

from __future__ import annotations

import os

import pytest

from jointguard.host_tools import cxxrtl


@pytest.fixture(scope="session", autouse=True)
def cxxrtl_model_cache(request, tmp_path_factory):
    if os.environ.get(cxxrtl.CACHE_ENV):
        yield cxxrtl.default_cache_dir()
        return
    cache = getattr(request.config, "cache", None)
    path = cache.mkdir("cxxrtl-models") if cache is not None else tmp_path_factory.mktemp("cxxrtl-models")
    saved = os.environ.get(cxxrtl.CACHE_ENV)
    os.environ[cxxrtl.CACHE_ENV] = str(path)
    yield path
    if saved is None:
        del os.environ[cxxrtl.CACHE_ENV]
    else:
        os.environ[cxxrtl.CACHE_ENV] = saved

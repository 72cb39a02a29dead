"""A localizer started after the classifier still learns the model's p_los (it queries model/classifier)."""

from __future__ import annotations

import pytest

from blepos.tools.demo import bundled
from blepos.engine.model import LosModel

from zenoh_helpers import Pipeline, client_config, service_output, wait_for

import zenoh


@pytest.mark.integration
def test_late_localizer_queries_the_model_info():
    p_los = LosModel.load(bundled("model")).p_los
    with Pipeline(bundled("site"), bundled("model")) as pipe:
        with zenoh.open(client_config(pipe.endpoint)) as session:
            pipe.wait_alive(session)
            # the classifier has announced its model already; a new localizer must ask for it
            pipe.kill("localizer")
            late = pipe.start("localizer")
            pipe.wait_alive(session, names=("localizer",))
            want = f"(p_los {p_los:.3f})"
            assert wait_for(lambda: want in service_output(late), timeout=30.0), service_output(late)[-2000:]
    assert pipe.exit_codes["localizer"] == 0

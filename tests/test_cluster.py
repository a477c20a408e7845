"""The plan and smooth stages on a real dask.distributed cluster on loopback:
byte-identical to the local run."""

from __future__ import annotations

import hashlib

import pytest

from pipeline import paths
from stages import filter as filter_stage, plan, sample, smooth

distributed = pytest.importorskip("distributed", reason="the test extra installs dask[distributed]")


@pytest.fixture(scope="module")
def cluster():
    # a scheduler and two worker processes, listening on loopback only
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as c:
        yield c.scheduler_address


def md5(p):
    return hashlib.md5(p.read_bytes()).hexdigest()


def test_dask_backend_matches_local_byte_for_byte(ws2d, cluster):
    params = ws2d.params()
    sample.run_sample(params, ws2d.path)
    plan.run_plan(params, ws2d.path)
    filter_stage.run_filter(params, ws2d.path)
    smooth.run_smooth(params, ws2d.path)
    local = {p: md5(ws2d.file(p)) for p in (paths.PATHS_RAW, paths.PATHS_SMOOTH)}
    ws2d.write_params("data/envs/tiny2d.yaml", resources={"backend": "dask", "address": cluster})
    params = ws2d.params()
    assert params.resources.backend == "dask"
    plan.run_plan(params, ws2d.path)
    filter_stage.run_filter(params, ws2d.path)
    smooth.run_smooth(params, ws2d.path)
    assert {p: md5(ws2d.file(p)) for p in local} == local
    with distributed.Client(cluster) as client:
        prefixes = client.run_on_scheduler(
            lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
    assert any("run_with_retry" in p for p in prefixes), prefixes  # the chunks ran on dask


def test_dask_backend_without_address_says_what_to_set(ws2d):
    ws2d.write_params("data/envs/tiny2d.yaml", resources={"backend": "dask", "address": ""})
    params = ws2d.params()
    sample.run_sample(params, ws2d.path)
    from pipeline.errors import PipelineError

    with pytest.raises(PipelineError, match="set resources.address"):
        plan.run_plan(params, ws2d.path)

"""The pipeline on a real dask.distributed LocalCluster (worker processes, TCP on 127.0.0.1)."""

from __future__ import annotations

import dataclasses

import pytest
from click.testing import CliRunner
from collection_fixtures import write_family

from morphoalign.cli import cli
from morphoalign.collection.export import read_pairs_csv

distributed = pytest.importorskip("dask.distributed")

ARGS = ["--no-report", "--points", "30", "--method", "local"]


@pytest.mark.slow
def test_local_cluster_gives_the_local_results(tmp_path):
    write_family(tmp_path / "in", 5, seed=31)
    local = CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(tmp_path / "local"), *ARGS,
                                     "--workers", "1"])
    assert local.exit_code == 0, local.output
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  protocol="tcp", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        result = CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(tmp_path / "dask"), *ARGS,
                                          "--scheduler", cluster.scheduler_address])
        assert result.exit_code == 0, result.output
        assert "(10 computed, 0 already stored)" in result.stdout
        with distributed.Client(cluster.scheduler_address) as client:
            # The run is over and released everything it sent.
            assert client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) == 0
    for name in ("distances.csv", "energies.csv", "transforms.json", "landmarks.csv"):
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    strip = lambda rows: [dataclasses.replace(r, seconds=0.0) for r in rows]  # noqa: E731
    assert strip(read_pairs_csv(tmp_path / "dask" / "pairs.csv")) == strip(read_pairs_csv(tmp_path / "local" / "pairs.csv"))


def test_unreachable_scheduler_is_a_user_error(tmp_path, monkeypatch):
    write_family(tmp_path / "in", 3, seed=32)

    def refuse(*args, **kwargs):
        raise OSError("Timed out trying to connect to tcp://127.0.0.1:9")

    monkeypatch.setattr(distributed, "Client", refuse)
    result = CliRunner().invoke(cli, ["align", str(tmp_path / "in"), "--out", str(tmp_path / "out"), *ARGS,
                                      "--scheduler", "tcp://127.0.0.1:9"])
    assert result.exit_code == 1
    assert "--scheduler: cannot connect to tcp://127.0.0.1:9" in result.output

"""The browser's plan page and the on-demand compression-study flow over a product store."""

from __future__ import annotations

import json
import re
import warnings

import pytest
import tifffile
from browser_fixtures import build_fixture_store

from browser.app import create_app
from mitk_ops.planning import plan_stack, relief_from_depth_map
from store.layout import StackPaths

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    from fastapi.testclient import TestClient


@pytest.fixture(scope="module")
def fixture_store(tmp_path_factory):
    return build_fixture_store(tmp_path_factory.mktemp("store"))


def test_plan_page_shows_the_relief_and_the_images_it_would_have_needed(fixture_store):
    depth = tifffile.imread(
        StackPaths(fixture_store.root, "sim", 1, "sim-0001-a").merge / "depth_mm.tif"
    )
    expected = plan_stack(relief_from_depth_map(depth))
    with TestClient(create_app(fixture_store.root)) as client:
        stack_page = client.get("/rovers/sim/sols/1/stacks/sim-0001-a").text
        assert 'href="/rovers/sim/sols/1/stacks/sim-0001-a/plan"' in stack_page
        page = client.get("/rovers/sim/sols/1/stacks/sim-0001-a/plan")
        assert page.status_code == 200
        html = page.text
        relief = re.search(r"map: <strong>([0-9.]+) mm", html).group(1)
        assert float(relief) == pytest.approx(expected.relief_mm, abs=0.005)
        assert re.search(r'id="needed">(\d+)<', html).group(1) == str(expected.n_images)
        assert html.count('<tr data-n="') == len(expected.options)
        assert 'id="no-study"' in html and "mitk plan sol" in html  # not computed yet
        no_depth = client.get("/rovers/opportunity/sols/1234/stacks/opp-1234-a/plan").text
        assert 'id="no-depth"' in no_depth and 'id="advice"' not in no_depth
        assert client.get("/rovers/sim/sols/1/stacks/nope/plan").status_code == 404


@pytest.mark.slow
def test_compression_study_flow_writes_each_stacks_study_and_the_page_shows_it(
    tmp_path, prefect_api
):
    from flows.downlink import store_settings
    from flows.plan import compression_study_flow
    from mitk_ops.errors import BadInputError
    from mitk_ops.simulate_downlink import write_demo_downlink
    from store.catalog import Catalog
    from tasks.ingest import ingest_stack, scan_inbox

    demo = write_demo_downlink(
        tmp_path / "inbox", n_rovers=1, n_sols=1, n_stacks=1, n_images=3, binning=4,
        shadow_stacks=0, seed=60,
    )  # fmt: skip
    store = tmp_path / "store"
    # the study needs only what ingest stores (raw/ copies, stack.json, the catalog)
    (job,) = scan_inbox.fn(str(demo.folder)).jobs
    ingest_stack.fn(job, store_settings(store))
    with Catalog(store) as catalog:
        (stack,) = catalog.stacks("opportunity", 5104)
    results = compression_study_flow(
        store=str(store), rover="opportunity", sol=5104, rates=[1.0, 4.0], codecs=["jpeg2000"]
    )
    outcome = results[stack.stack_id]
    assert not outcome["reused"] and outcome["recommended_bits_per_pixel"] in (1.0, 4.0)
    paths = StackPaths(store, "opportunity", 5104, stack.stack_id)
    document = json.loads((paths.plan / "compression.json").read_text())
    assert [r["target_bits_per_pixel"] for r in document["rates"]] == [1.0, 4.0]
    assert (
        document["rates"][0]["registration_diff_px"] > document["rates"][1]["registration_diff_px"]
    )
    assert len(document["inputs"]) == 3 and document["cache_key"].startswith("mitk-compression-")
    # same inputs, parameters and versions: kept; other rates: a new study
    again = compression_study_flow(
        store=str(store), rover="opportunity", sol=5104, rates=[1.0, 4.0], codecs=["jpeg2000"]
    )
    assert again[stack.stack_id]["reused"]
    with pytest.raises(BadInputError):
        compression_study_flow(store=str(store), rover="opportunity", sol=5104, stack_ids=["x"])
    with TestClient(create_app(store)) as client:
        html = client.get(f"/rovers/opportunity/sols/5104/stacks/{stack.stack_id}/plan").text
        assert 'id="compression-rates"' in html and html.count('data-codec="jpeg2000"') == 2
        assert 'id="no-depth"' in html  # not merged: no depth-from-focus map yet
        chart = re.search(r'id="compression-chart" src="([^"]+)"', html).group(1)
        response = client.get(chart)
        assert response.status_code == 200 and response.headers["content-type"] == "image/png"


def test_plan_sol_refuses_a_missing_store(tmp_path, capsys):
    from flows.cli import main

    assert (
        main(["plan", "sol", "--store", str(tmp_path / "nope"), "--rover", "sim", "--sol", "1"])
        == 2
    )
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "nope").exists()

"""Shared fixtures: simulated MI stacks (built once per session) and paths to real MER data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mitk_ops.simulate import SimulatedStack, simulate_stack

DATA = Path(__file__).parent / "data" / "mer"
MI_FRAME = DATA / "1m581290805ilfd2fcp2907m2m1.img"


#: Fixtures that simulate or process full-size (1024x1024) stacks, run whole commands or start
#: Prefect: a test that uses one (directly or through another fixture) is `slow`, i.e. not in
#: `make test-fast`, whichever module it is in.
SLOW_FIXTURES = frozenset({
    "flat_stack", "shadow_stack", "rough_stack", "rough_processed", "prefect_api",
    "simulated_dir", "shadowed_stack", "runs", "processed", "motorcycle_result",
})
#: Doctests (numpydoc Examples) that run a whole study, registration or simulation.
SLOW_DOCTESTS = frozenset({
    "mitk_ops.compression.compression_study", "mitk_ops.mosaic.register_meshes",
    "mitk_ops.simulate_stereo.simulate_stereo_stack", "mitk_ops.process.process_stack",
    "mitk_ops.stacks.scan_downlink",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())) or item.name in SLOW_DOCTESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def flat_stack() -> SimulatedStack:
    """Full-size MI stack of a flat target: 5 images, exposure changing by +-15 % / +-60 DN."""
    return simulate_stack(n_images=5, relief_mm=0.0, seed=11, gain_range=0.15, offset_range_dn=60)


@pytest.fixture(scope="session")
def shadow_stack() -> SimulatedStack:
    """Flat target with a cast shadow over 20 % of the frame in images 1 and 3."""
    return simulate_stack(
        n_images=5, relief_mm=0.0, seed=12, shadow_images=(1, 3), shadow_coverage=0.2
    )


@pytest.fixture(scope="session")
def rough_stack() -> SimulatedStack:
    """Full-size MI stack of a rough rock: 12 mm relief, >= 5 px of parallax at the edges."""
    return simulate_stack(n_images=5, relief_mm=12.0, seed=13)


@pytest.fixture(scope="session")
def small_rough_stack() -> SimulatedStack:
    """Binned 2x2 (512x512) rough stack for fast checks."""
    return simulate_stack(n_images=4, relief_mm=8.0, seed=14, binning=2)


def seen_by_all(stack: SimulatedStack, border_px: int = 8) -> np.ndarray:
    """Reference pixels whose surface point every image sees (away from the frame border)."""
    mask = np.all([np.isfinite(m[..., 0]) for m in stack.correspondence_maps], axis=0)
    edge = np.zeros_like(mask)
    edge[border_px:-border_px, border_px:-border_px] = True
    return mask & edge


@pytest.fixture(scope="session")
def rough_processed(rough_stack):
    """Registration and parallax maps of the rough stack (computed once)."""
    from mitk_ops.parallax import estimate_stack_parallax
    from mitk_ops.register import register_stack

    registrations = register_stack(rough_stack.images)
    parallax = estimate_stack_parallax(rough_stack.images, registrations)
    return registrations, parallax


@pytest.fixture(scope="module")
def prefect_api(tmp_path_factory):
    """Prefect's test harness (its own database) and a throw-away result folder, per module."""
    from prefect.settings import (
        PREFECT_RESULTS_LOCAL_STORAGE_PATH,
        PREFECT_SERVER_ANALYTICS_ENABLED,
        temporary_settings,
    )
    from prefect.testing.utilities import prefect_test_harness

    results = tmp_path_factory.mktemp("prefect-results")
    with pytest.MonkeyPatch.context() as patch:
        # offline machines: the analytics heartbeat only makes "database is locked" noise
        patch.setenv("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
        with (
            temporary_settings(
                {
                    PREFECT_SERVER_ANALYTICS_ENABLED: False,
                    PREFECT_RESULTS_LOCAL_STORAGE_PATH: results,
                }
            ),
            prefect_test_harness(server_startup_timeout=60),
        ):
            yield


def blinded_shadow_result(image):
    """What a shadow check that sees nothing returns for `image` (`mitk_ops.shadow.
    ShadowResult`: no shadow, the image unchanged), to stand in for `remove_shadow`."""
    from mitk_ops.shadow import ShadowResult

    image = np.asarray(image, np.float32)
    zeros = np.zeros(image.shape, np.float32)
    return ShadowResult(False, zeros.astype(bool), zeros, image.copy(),
                        {"reason": "no shadow: blinded"})

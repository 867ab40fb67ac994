"""DIS flow frontend: displacement on the BA grid, confidence from consistency and texture."""

import cv2
import numpy as np
import pytest

from nerfslam.tracking.flow import DISFlow, FlowConfig, forward_backward_error, texture_confidence


def textured(height: int, width: int, seed: int = 0, blur: int = 4) -> np.ndarray:
    """Smooth random texture ``(H, W, 3)`` in [0, 1]: noise upsampled ``blur`` times (band-limited
    so that flow is well defined)."""
    rng = np.random.default_rng(seed)
    noise = rng.random((height // blur, width // blur)).astype(np.float32)
    image = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.repeat(np.clip(image, 0, 1)[..., None], 3, axis=2)


def test_shift_recovered_on_ba_grid():
    big = textured(160, 200)
    a, b = big[20:140, 20:180], big[20:140, 16:176]  # b shows a moved 4 px to the right
    flow = DISFlow(FlowConfig(), ba_width=40, ba_height=30)
    pair = flow.pair(flow.prepare(a), flow.prepare(b))
    assert pair.flow_ab.shape == (30, 40, 2) and pair.conf_ab.shape == (30, 40)
    inner = (slice(4, -4), slice(4, -4))
    # 4 px at full resolution is 1 px on the 1/4 grid.
    assert np.median(pair.flow_ab[inner][..., 0]) == pytest.approx(1.0, abs=0.05)
    assert np.median(pair.flow_ba[inner][..., 0]) == pytest.approx(-1.0, abs=0.05)
    assert abs(np.median(pair.flow_ab[inner][..., 1])) < 0.05
    # The smooth texture's weaker structure-tensor direction holds it to a moderate confidence.
    assert np.median(pair.conf_ab[inner]) > 0.2
    # The keyframe test's flow is the plain block average, the pair's the confidence-weighted one.
    assert np.allclose(flow.forward(flow.prepare(a), flow.prepare(b))[inner], pair.flow_ab[inner], atol=0.05)


def test_a_finer_pair_flow_leaves_the_keyframe_test_at_the_presets_scale():
    """``finest_scale`` refines the BA's pairs only: the per-frame keyframe test's flow is the same
    as the preset's, and the pairs' flow is not."""
    big = textured(200, 260, blur=2)
    flow_images = big[20:180, 20:240], big[17:177, 14:234]
    preset, fine = (DISFlow(FlowConfig(finest_scale=scale), ba_width=55, ba_height=40) for scale in (-1, 0))
    images = [fine.prepare(x) for x in flow_images]
    assert np.array_equal(fine.forward(*images), preset.forward(*images))
    assert not np.array_equal(fine.pair(*images).flow_ab, preset.pair(*images).flow_ab)


def test_a_long_shift_is_found_from_an_initial_flow_and_lost_without_it():
    """40 px at full resolution (10 on the 1/4 BA grid) is beyond DIS's pyramid on a 160 px image;
    seeded with a BA-grid flow 1 BA pixel off, DIS refines it to the shift, both ways."""
    big = textured(160, 240)
    a, b = big[20:140, 40:200], big[20:140, 0:160]  # b shows a moved 40 px to the right
    flow = DISFlow(FlowConfig(), ba_width=40, ba_height=30)
    fa, fb = flow.prepare(a), flow.prepare(b)
    inner = (slice(4, -4), slice(14, -4))  # pixels of a that stay in b
    plain = flow.pair(fa, fb)
    assert abs(np.median(plain.flow_ab[inner][..., 0]) - 10.0) > 2.0
    guess = np.zeros((30, 40, 2), np.float32)
    guess[..., 0] = 9.0
    seeded = flow.pair(fa, fb, guess, -guess)
    assert np.median(seeded.flow_ab[inner][..., 0]) == pytest.approx(10.0, abs=0.05)
    assert np.median(seeded.flow_ba[4:-4, 4:-14][..., 0]) == pytest.approx(-10.0, abs=0.05)
    assert np.median(seeded.conf_ab[inner]) > 0.2 > np.median(plain.conf_ab[inner])


def test_confidence_drops_where_forward_backward_disagree():
    """A patch moves 8 px over a static background: the background it covers in ``b`` has no
    match, so its flow does not map back and its confidence falls."""
    background, patch = textured(120, 160, seed=1, blur=2), textured(64, 48, seed=2, blur=2)
    a, b = background.copy(), background.copy()
    a[28:92, 48:96] = patch
    b[28:92, 56:104] = patch
    # A small texture threshold leaves the forward-backward term as what varies.
    flow = DISFlow(FlowConfig(texture_tau=0.01), ba_width=40, ba_height=30)
    pair = flow.pair(flow.prepare(a), flow.prepare(b))
    assert pair.flow_ab[9:21, 14:22, 0].mean() == pytest.approx(2.0, abs=0.2)
    occluded = pair.conf_ab[9:21, 24:26].mean()  # background x in [96, 104) of a
    static = pair.conf_ab[:, :8].mean()
    assert static > 0.8
    assert occluded < 0.5 * static


def test_forward_backward_error_of_consistent_and_inconsistent_flow():
    h, w = 20, 30
    fwd = np.zeros((h, w, 2), np.float32)
    fwd[..., 0] = 2.0
    bwd = np.zeros_like(fwd)
    bwd[..., 0] = -2.0
    error, inside = forward_backward_error(fwd, bwd)
    assert np.allclose(error[inside], 0.0, atol=1e-5)
    assert not inside[:, -2:].any() and inside[:, :-2].all()
    bwd[5:10, 10:20, 1] = 3.0
    error, _ = forward_backward_error(fwd, bwd)
    assert np.allclose(error[5:10, 8:18], 3.0, atol=1e-5)


def test_texture_confidence_zero_on_flat_and_edges_high_on_texture():
    flat = np.full((20, 20), 128, np.uint8)
    assert np.allclose(texture_confidence(flat, 0.03), 0.0)
    # Stripes fix only the flow across them (the aperture problem): no confidence.
    stripes = (np.arange(20) // 2 % 2).astype(np.uint8)[None].repeat(20, 0)
    assert np.allclose(texture_confidence(stripes * 255, 0.03), 0.0)
    checkers = (stripes ^ stripes.T) * 255
    assert texture_confidence(checkers, 0.03)[5:15, 5:15].min() > 0.9


def test_bad_preset_is_rejected():
    with pytest.raises(ValueError, match="preset"):
        FlowConfig(preset="slowest")

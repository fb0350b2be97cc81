"""The browser's WebRTC transport asks for the rendition the viewer chose (docs/SERVER.md
"Renditions"): headless Chromium in its own network namespace (the netns_webrtc fixture,
tests/conftest.py: Chromium offers no loopback candidates) posts
``/offer?session=ID&codec=CODEC``. A codec the stream has is played; one it lacks is refused
at signaling (406) and the page says so, without retrying."""
from __future__ import annotations

import pytest

from tests.support.viewer_page import message, no_page_errors, state, wait_shown

pytestmark = [pytest.mark.serial, pytest.mark.browser, pytest.mark.timeout(300)]  # serial: a network namespace
VIEWPORT = (240, 180)


def test_webrtc_offer_carries_the_chosen_rendition(netns_webrtc):
    b, origin = netns_webrtc
    page = b.new_page(viewport=VIEWPORT)
    try:
        # ?codec= in the page URL forces the rendition (web/decode/renditions.js)
        page.goto(f"{origin}/view/tiny_vp9?transport=webrtc&codec=vp9")
        wait_shown(page, 3)
        s = state(page)
        assert s["transport"] == "webrtc" and s["connection"] == "open" and s["gaussians"] > 0, s
        no_page_errors(page)
    finally:
        page.context.close()
        b.contexts.remove(page.context)
    page = b.new_page(viewport=VIEWPORT)
    try:
        page.goto(f"{origin}/view/tiny_hevc?transport=webrtc&codec=vp9")  # an HEVC-only stream
        page.wait_for_function("() => window.tele360?.state?.connection === 'failed'", timeout=60000)
        m = message(page)
        assert "stream tiny_hevc has no vp9 rendition (it has hevc)" in m["text"] and "4406" in m["text"], m
        assert page.evaluate("window.tele360.state.reconnects") == 0  # final: not retried
        assert page.evaluate("window.tele360.state.framesShown") == 0
    finally:
        page.context.close()
        b.contexts.remove(page.context)

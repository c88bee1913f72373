"""The dashboard's live map card in real headless Chromium: the vehicle's live map
beside the current version, and the operator adopting it as a new version."""

from __future__ import annotations

import pytest

from tests.topside.routers.test_livemap import live_map
from tests.topside.support import map_text, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_the_operator_sees_and_adopts_the_live_map(browser, server, vehicle):
    srv, client = server
    client.put("/api/map", content=map_text())
    page = browser.new_page()
    try:
        page.goto(srv.url)
        card = page.get_by_test_id("live-map")
        card.wait_for()
        page.wait_for_function(  # once the card's first fetch has answered
            "document.querySelector('[data-testid=live-tags]').textContent === 'none received'",
            timeout=10_000,
        )
        assert page.get_by_test_id("adopt-live-map").is_disabled()
        vehicle.put("live_map", live_map(shift_m=0.004))
        page.wait_for_function(
            "document.querySelector('[data-testid=live-tags]').textContent.startsWith('3')",
            timeout=10_000,
        )
        assert "gravity-aligned" in page.get_by_test_id("live-tags").inner_text()
        assert "anchored on tag 0" in page.get_by_test_id("live-start").inner_text()
        diff = page.get_by_test_id("live-diff").inner_text()
        assert diff.startswith("v1:") and "new 5" in diff and "4.0 mm" in diff
        page.get_by_test_id("adopt-live-map").click()
        page.wait_for_function(
            "document.querySelector('[data-testid=live-result]').textContent.includes('version 2')",
            timeout=10_000,
        )
        row = page.locator("#versions tr[data-version='2']")
        row.wait_for()
        assert "live" in row.inner_text()
        assert vehicle.wait_version(2)["tags"][-1]["id"] == 5
        # now the current version is the live map: nothing moved
        diff = page.get_by_test_id("live-diff")
        wait_for(lambda: diff.inner_text().startswith("v2:"), what="the diff against v2")
        assert "0.0 mm" in diff.inner_text() and "new" not in diff.inner_text()
    finally:
        page.close()

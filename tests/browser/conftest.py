"""Browser tests: a real ``exoworlds serve`` (API, console and 3D viewer) driven through
Debian's Chromium by Playwright, headless.

Every page a test opens is watched: a JavaScript error, an unhandled rejection or a
failed load of anything but an API answer the console shows in words fails the test.
Screenshots go to ``artifacts/screenshots/``.
"""

from collections.abc import Callable, Iterator

import pytest
from playwright.sync_api import BrowserContext, Page, Playwright, expect, sync_playwright

from tests.browser.support import Server, WatchedPage, launch

# On a busy 2-core machine a request and the redraw after it can take seconds; an
# expectation that holds waits no longer for this, one that fails only fails later.
expect.set_options(timeout=15_000)


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[Server]:
    started = Server(tmp_path_factory.mktemp("server") / "data")
    yield started
    started.stop()


@pytest.fixture(autouse=True)
def no_lost_control(request) -> Iterator[None]:
    """No test here stalls the loop past the drives' timeout: with the console, the
    viewer and the subject display open, the rig must never lose control. A stop the
    machine caused (the rig measured that it was not scheduled through the stall) was
    the product doing right: it is reported with its figures, not failed; a stall in
    which the rig was busy is ours, and fails."""
    if "server" not in request.fixturenames:
        yield
        return
    server = request.getfixturevalue("server")
    before = server.control_record()
    yield
    after = server.control_record()
    host, ours = after.since(before)
    for stop in host:
        request.node.user_properties.append(("host_stall_stop", stop))
    assert not ours, f"protective stops: {ours} ({after.late_ticks} ticks > 1 ms late)"


@pytest.fixture(scope="session")
def playwright_driver() -> Iterator[Playwright]:
    with sync_playwright() as driver:
        yield driver


@pytest.fixture(scope="session")
def browser(playwright_driver, tmp_path_factory) -> Iterator[BrowserContext]:
    context = launch(playwright_driver, tmp_path_factory.mktemp("chromium-profile"))
    yield context
    context.close()


@pytest.fixture
def pages(browser) -> Iterator[Callable[..., Page]]:
    """Open pages; every page the test opens (also popups) must be free of JavaScript
    errors at the end."""
    opened: list[WatchedPage] = []

    def watch(page: Page) -> None:
        opened.append(WatchedPage(page))

    browser.on("page", watch)

    def open_page(*, viewer: bool = False) -> Page:
        page = browser.new_page()
        # The viewer's WebGL is the heaviest thing a page does; a test that does not
        # look at it keeps it off (the console remembers the choice in localStorage).
        page.add_init_script(
            f"localStorage.setItem('exoworlds.viewer', '{'on' if viewer else 'off'}')"
        )
        return page

    yield open_page
    browser.remove_listener("page", watch)
    errors = [error for watched in opened for error in watched.errors]
    for watched in opened:
        if not watched.page.is_closed():
            watched.page.close()
    assert not errors, "JavaScript errors:\n" + "\n".join(errors)

"""The session page loads plotly.js under the page policy with no refused style.

The page's own module is left out (a signed-out browser would be sent to sign in), so what
is checked is plotly.js's load under the policy. The reference is chromium itself: with the
policy's style hashes taken out, chromium refuses plotly.js's style sheet and names the hash
it would have allowed, which must be one the service sends; with the service's own policy,
nothing is refused. plotly.js's global rules come from a vendored style sheet that the
session page links with plotly.js's switch, and chromium, with no policy, shows they are
the rules the served bundle would add itself.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from tests.browser.conftest import watch
from tests.e2e.conftest import Server

_HASHES = re.compile(r" 'sha256-[A-Za-z0-9+/=]+'")
_FRONTEND = Path(__file__).resolve().parents[2] / "frontend"
_VENDOR_LINK = re.compile(
    r'<link rel="stylesheet" href="/static/(css/vendor/plotly\.js-([0-9.]+)\.css)"'
    r' id="plotly\.js-style-global" class="no-inline-styles">'
)


def _violations(page: Any) -> list[dict[str, Any]]:
    return list(page.evaluate("() => window.__violations"))


def _open_session_page(context: Any, server: Server, *, strip_hashes: bool) -> tuple[Any, str]:
    w = watch(context, server)
    sent: dict[str, str] = {}

    def route(r: Any) -> None:
        response = r.fetch()
        headers = dict(response.headers)
        sent["csp"] = headers["content-security-policy"]
        if strip_hashes:
            headers["content-security-policy"] = _HASHES.sub("", sent["csp"])
        r.fulfill(response=response, headers=headers)

    w.page.add_init_script(
        "window.__violations = [];"
        "document.addEventListener('securitypolicyviolation', (e) => window.__violations.push("
        "{directive: e.violatedDirective, source: e.sourceFile}));"
    )
    w.page.route(f"{server.base}/sessions/1", route)
    # the page's own module would send a signed-out browser to the sign-in page: this test
    # is about plotly.js under the policy, so the module is left out
    w.page.route(
        f"{server.base}/static/js/session.js",
        lambda r: r.fulfill(body="", content_type="text/javascript"),
    )
    w.page.goto(f"{server.base}/sessions/1")
    w.page.wait_for_function("() => typeof Plotly === 'object'")
    return w, sent["csp"]


def test_plotly_loads_under_the_page_policy_with_no_refused_style(
    server: Server, context: Any
) -> None:
    w, csp = _open_session_page(context, server, strip_hashes=False)
    assert "unsafe-inline" not in csp
    assert _violations(w.page) == []
    assert not [e for e in w.console_errors if "Content Security Policy" in e]


def test_chromium_asks_for_exactly_the_hash_the_service_sends(server: Server, context: Any) -> None:
    w, csp = _open_session_page(context, server, strip_hashes=True)
    refused = [v for v in _violations(w.page) if v["directive"] == "style-src-elem"]
    assert refused, "without its hashes the policy should refuse plotly.js's style sheet"
    assert all(v["source"].endswith("/static/vendor/plotly.min.js") for v in refused)
    asked = {
        m.group(1)
        for e in w.console_errors
        for m in [re.search(r"a hash \('(sha256-[A-Za-z0-9+/=]+)'\)", e)]
        if m
    }
    assert asked, w.console_errors
    assert {f"'{h}'" for h in asked} == {s.strip() for s in _HASHES.findall(csp)}


def test_the_vendored_style_sheet_holds_the_served_plotly_js_rules(
    server: Server, context: Any
) -> None:
    link = _VENDOR_LINK.search((_FRONTEND / "session.html").read_text(encoding="utf-8"))
    assert link, "session.html should link plotly.js's rules with plotly.js's switch"
    w = watch(context, server)
    # a page of this origin with no policy and no switch: plotly.js adds its rules itself
    w.page.route(
        f"{server.base}/plotly-rules",
        lambda r: r.fulfill(
            body='<!doctype html><script src="/static/vendor/plotly.min.js"></script>'
            f'<link rel="stylesheet" href="/static/{link.group(1)}" id="vendored">',
            content_type="text/html",
        ),
    )
    w.page.goto(f"{server.base}/plotly-rules")
    w.page.wait_for_function("() => typeof Plotly === 'object'")
    assert w.page.evaluate("() => Plotly.version") == link.group(2)
    added, vendored = w.page.evaluate(
        "() => [document.getElementById('plotly.js-style-global'),"
        " document.getElementById('vendored')].map((e) =>"
        " Array.from(e.sheet.cssRules, (r) => r.cssText))"
    )
    assert added, "plotly.js should add its global rules on a page with no switch"
    # plotly.js inserts each rule at the start of its sheet
    assert vendored == added[::-1]
    w.check()

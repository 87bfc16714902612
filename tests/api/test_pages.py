"""The pages' Content Security Policy and the inline style sheets of plotly.js it allows.

The hashes are checked against two references the project did not compute: the CSP Level 3
specification's own example, and, in ``tests/browser/test_csp.py``, the hash that chromium
names when it refuses plotly.js's style sheet.
"""

from __future__ import annotations

import re
from pathlib import Path

import plotly
import pytest
from fastapi.testclient import TestClient

from cardiopace.api.pages import csp_hash, inline_style_sheets, page_csp, plotly_page_csp

PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def test_csp_hash_matches_the_specification_example() -> None:
    # expected: W3C CSP Level 3, "Hash usage for script elements", the hash of
    # alert('Hello, world.');
    assert csp_hash("alert('Hello, world.');") == (
        "'sha256-qznLcsROx4GACP2dm0UCKCzCG+HiZ1guq6ZZDob/Tng='"
    )


@pytest.mark.parametrize(
    ("literal", "value"),
    [
        ("'a{b:c}'", "a{b:c}"),
        ('"a{content:\\"x\\"}"', 'a{content:"x"}'),
        ("`a{b:c}\nd{e:f}`", "a{b:c}\nd{e:f}"),
        ("'\\x41\\u0042\\u{43}\\n\\\\'", "ABC\n\\"),
        ("'a\\\nb'", "ab"),
        ("'it\\'s'", "it's"),
    ],
)
def test_style_literals_are_read_as_javascript_reads_them(literal: str, value: str) -> None:
    bundle = f'x();var e=document.createElement("style");e.id="i",e.textContent={literal},y();'
    assert inline_style_sheets(bundle) == (value,)


def test_a_style_element_without_a_literal_is_skipped() -> None:
    # plotly's addStyleRule: an empty sheet filled later by insertRule
    bundle = (
        'n=document.createElement("style"),n.setAttribute("id",i),'
        'n.appendChild(document.createTextNode("")),document.head.appendChild(n);'
    )
    assert inline_style_sheets(bundle) == ()


@pytest.mark.parametrize("literal", ["`a${b}c`", "'never ends"])
def test_a_sheet_known_only_at_run_time_is_an_error(literal: str) -> None:
    bundle = f'var e=document.createElement("style");e.textContent={literal}'
    with pytest.raises(ValueError, match="literal"):
        inline_style_sheets(bundle)


def test_policy_allows_only_this_origin_and_the_given_hashes() -> None:
    h = csp_hash("a{b:c}")
    policy = dict(d.strip().split(" ", 1) for d in page_csp([h, h]).split(";"))
    assert policy["style-src"] == f"'self' {h}"
    assert policy["script-src"] == "'self'"
    assert "unsafe-inline" not in page_csp([h])
    assert page_csp().count("sha256") == 0


def test_the_installed_plotly_bundle_has_its_sheets_hashed() -> None:
    bundle = PLOTLY_JS.read_text(encoding="utf-8")
    sheets = inline_style_sheets(bundle)
    # every <style> plotly.js writes at load is one of these, or addStyleRule's sheet
    # (skipped by the pages' no-inline-styles link)
    assert len(sheets) == len(re.findall(r'createElement\("style"\)', bundle)) - 1
    assert all(".maplibregl-" in s for s in sheets)
    for sheet in sheets:
        assert csp_hash(sheet) in plotly_page_csp()


def test_every_page_is_served_with_the_policy(client: TestClient) -> None:
    for path in ("/", "/subjects", "/sessions/new", "/sessions/1", "/cue/x", "/sensor/x"):
        r = client.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-security-policy"] == plotly_page_csp(), path


def test_static_files_carry_the_policy_too(client: TestClient) -> None:
    # the pages' HTML is reachable under /static as well: not a way around the policy
    for path in ("/static/session.html", "/static/index.html", "/static/css/app.css"):
        r = client.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-security-policy"] == plotly_page_csp(), path


def test_static_serves_the_pages_assets_and_not_the_tooling_beside_them(
    client: TestClient,
) -> None:
    # frontend/ also holds ESLint's package.json, lock, config and (once linted)
    # node_modules/: /static published them all
    for path in (
        "/static/package.json",
        "/static/package-lock.json",
        "/static/eslint.config.js",
        "/static/node_modules/eslint/package.json",
        "/static/css/../package.json",
    ):
        r = client.get(path)
        assert r.status_code == 404, path
        assert r.headers["content-security-policy"] == plotly_page_csp(), path
    for path in ("/static/js/session.js", "/static/js/session/plots.js", "/static/cue.html"):
        assert client.get(path).status_code == 200, path


def test_no_page_loads_anything_from_another_host(client: TestClient) -> None:
    # FastAPI's Swagger UI would load its script from a CDN: it is not served
    assert client.get("/docs").status_code == 404
    frontend = Path(__file__).resolve().parents[2] / "frontend"
    for page in frontend.glob("*.html"):
        text = page.read_text(encoding="utf-8")
        assert not re.search(r"""(src|href)=["']?(https?:)?//""", text), page.name

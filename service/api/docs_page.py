"""``/docs``: Swagger UI from the installed ``swagger-ui-bundle-v2`` package, never a CDN.

The page and its assets (``/docs/static/…``) come from this process, so ``/docs`` works
offline and runs no script from another origin on the origin where the dashboard keeps
the operator key; a ``Content-Security-Policy`` header holds the page to this origin.
The OpenAPI document declares the bearer scheme (:mod:`service.api.openapi_extra`), so
Authorize takes an API key and "Try it out" sends it. ReDoc (a CDN page) is off.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

STATIC = "/docs/static"
#: Scripts, styles and images from this origin only (the page's one inline script starts
#: Swagger UI); requests ("Try it out") to this origin only.
CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; connect-src 'self'; frame-ancestors 'none'"
)


def install_docs(app: FastAPI) -> None:
    """Serve ``/docs`` and its assets; the app is created with ``docs_url=None``."""
    title = f"{app.title} — API"

    async def docs() -> HTMLResponse:
        page = get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=title,
            swagger_js_url=f"{STATIC}/swagger-ui-bundle.js",
            swagger_css_url=f"{STATIC}/swagger-ui.css",
            swagger_favicon_url=f"{STATIC}/favicon-32x32.png",
            swagger_ui_parameters={"persistAuthorization": False},
        )
        page.headers["Content-Security-Policy"] = CSP
        page.headers["Cache-Control"] = "no-store"
        return page

    app.add_api_route("/docs", docs, methods=["GET"], include_in_schema=False)
    app.mount(STATIC, StaticFiles(directory=str(swagger_ui_path)), name="docs-static")

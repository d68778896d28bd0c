"""``/docs`` without a network: Swagger UI's script, style and icon are served by the
service itself from the ``swagger-ui-bundle`` package's copy of swagger-ui-dist (pinned in
pyproject.toml), not fetched from a CDN: on an offline robot PC the page still works.
ReDoc (``/redoc``), which FastAPI also loads from a CDN, is not served."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.staticfiles import StaticFiles

#: Where the Swagger UI files are served (a path of this service).
DOCS_ASSETS_PATH = "/docs-assets"


def mount_offline_docs(app: FastAPI, docs_url: str = "/docs") -> None:
    """Serve Swagger UI at ``docs_url`` for ``app``'s OpenAPI document, its files at
    :data:`DOCS_ASSETS_PATH`. Create ``app`` with ``docs_url=None, redoc_url=None``."""
    from swagger_ui_bundle import swagger_ui_path

    app.mount(DOCS_ASSETS_PATH, StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")
    oauth2_redirect_url = f"{docs_url}/oauth2-redirect"

    @app.get(docs_url, include_in_schema=False)
    async def swagger_ui():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} - Swagger UI",
                                   swagger_js_url=f"{DOCS_ASSETS_PATH}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS_PATH}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS_PATH}/favicon-32x32.png",
                                   oauth2_redirect_url=oauth2_redirect_url)

    @app.get(oauth2_redirect_url, include_in_schema=False)
    async def swagger_ui_redirect():
        return get_swagger_ui_oauth2_redirect_html()

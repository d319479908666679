"""``GET /viewer``: a page that posts a dropped cloud file to ``/detect`` and draws its points and boxes in
bird's-eye view. Plain HTML and JavaScript kept in the package (``service/static/viewer.html``): no build
step, nothing fetched from elsewhere."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

router = APIRouter()

PAGE = Path(__file__).resolve().parent.parent / "static" / "viewer.html"


@lru_cache(maxsize=1)
def _page() -> str:
    return PAGE.read_text()


@router.get("/viewer", response_class=HTMLResponse, summary="a bird's-eye viewer page for /detect",
            include_in_schema=True)
def viewer() -> HTMLResponse:
    # The page is static; its only requests go back to this server's /detect.
    return HTMLResponse(_page(), headers={"Content-Security-Policy": "default-src 'self'; style-src 'self' "
                                          "'unsafe-inline'; script-src 'self' 'unsafe-inline'; img-src 'self' data:"})

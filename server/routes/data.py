"""Routes of the recorded data: episodes and their frames, events and camera views,
relabelling, an episode's video and the dataset export (Parquet)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import FileResponse, Response

from server.routes.common import Auth, Id, Login, Offset, live, unprocessable
from server.schemas import RelabelIn
from sim.vocab import VIEWS
from workflow.records import episode_detail, frame_jpeg, list_episodes

data_r = APIRouter(prefix="/api", tags=["data"])


@data_r.get("/episodes")
def episodes(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Offset = 0,
) -> dict:
    return list_episodes(live(request).engine, limit, offset)


@data_r.get("/episodes/{episode_id}")
def episode(
    request: Request,
    episode_id: Id,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Offset = 0,
) -> dict:
    return episode_detail(live(request).engine, episode_id, limit, offset)


@data_r.post("/episodes/{episode_id}/relabels", status_code=201, dependencies=Auth)
def add_relabel(request: Request, episode_id: Id, body: RelabelIn) -> dict:
    """Mark a recorded span as "should have intervened"; its uncorrected frames enter D_IA as
    type ``relabel`` with the reviewer's name."""
    from workflow.control import UNDERSTOOD, UnknownCommand
    from workflow.review import NotFound as ReviewNotFound
    from workflow.review import ReviewError, relabel

    try:
        return relabel(live(request).engine, episode_id, body.start, body.end, body.reviewer,
                       body.action, body.command)  # fmt: skip
    except ReviewNotFound as e:
        raise HTTPException(404, str(e)) from None
    except ReviewError as e:  # the span, the reviewer, nothing to relabel with
        raise unprocessable(None, str(e)) from None
    except UnknownCommand as e:
        raise unprocessable("command", str(e), understood=list(UNDERSTOOD)) from None
    except ValueError as e:  # a bad action channel
        raise unprocessable("action", str(e)) from None


@data_r.get("/episodes/{episode_id}/relabels")
def list_relabels(request: Request, episode_id: Id) -> dict:
    from workflow.review import relabels

    return {"relabels": relabels(live(request).engine, episode_id)}


@data_r.get("/episodes/{episode_id}/frames/{index}/views/{view}.jpg",
            response_class=Response, responses={200: {"content": {"image/jpeg": {}}}})  # fmt: skip
def frame_view(request: Request, episode_id: Id, index: Id, view: Literal[VIEWS]) -> Response:  # type: ignore[valid-type]
    return Response(frame_jpeg(live(request).engine, episode_id, index, view),
                    media_type="image/jpeg")  # fmt: skip


@data_r.get("/episodes/{episode_id}/video.mp4", response_class=FileResponse, dependencies=Login,
            responses={200: {"content": {"video/mp4": {}}}})  # fmt: skip
def episode_video_file(request: Request, episode_id: Id) -> FileResponse:
    """The recorded episode as an H.264 video (``workflow.videos``): its views, the bird's-eye
    view and the HUD. Rendered on request, one at a time (409 while another renders); with a
    token configured it needs the token or a dashboard login (it takes the CPU for seconds)."""
    from workflow.videos import VideoBusy, VideoError

    try:
        path = live(request).videos.render(live(request).engine, episode_id)
    except VideoBusy as e:
        raise HTTPException(409, str(e)) from None
    except VideoError as e:
        raise HTTPException(404, str(e)) from None
    return FileResponse(path, media_type="video/mp4", filename=f"episode-{episode_id}.mp4")


@data_r.get("/dataset/export", response_class=FileResponse, dependencies=Auth,
            responses={200: {"content": {"application/vnd.apache.parquet": {}}}})  # fmt: skip
def dataset_export(
    request: Request,
    table: Literal["frames", "episodes"] = "frames",
    images: Annotated[bool, Query(description="include the three JPEG columns")] = True,
) -> FileResponse:
    """One table as Parquet (``storage.export``), written in a child process at a lower
    priority, one export at a time, and served again while the database has not changed
    (``workflow.exports``); 409 while another export is being written."""
    from storage.export import ExportError
    from workflow.exports import ExportBusy

    try:
        path = request.app.state.exports.get(table, images)
    except ExportBusy as e:
        raise HTTPException(409, str(e), headers={"Retry-After": "10"}) from None
    except ExportError as e:
        raise HTTPException(503, str(e)) from None
    return FileResponse(path, filename=f"{table}.parquet",
                        media_type="application/vnd.apache.parquet")  # fmt: skip

"""What was measured: the newest frame set, one joint, a joint's history, the arm's fit."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.exceptions import RequestValidationError

from server.context import AppContext, check_token, context, known_joint, latest
from server.schemas import ArmReading, HistorySample, JointHistory, JointReading, problem
from tracker.io.poses import PosesFrame

UNAUTHORIZED = {401: problem("missing or wrong bearer token (a service with a token)")}
NOT_YET = {503: problem("no frame set fused yet: the cameras are starting")}
UNKNOWN_JOINT = {404: problem("unknown joint, or not measured in the newest frame set")}

router = APIRouter(prefix="/v1", dependencies=[Depends(check_token)], responses=UNAUTHORIZED)
Ctx = Annotated[AppContext, Depends(context)]
Latest = Annotated[PosesFrame, Depends(latest)]
Joint = Annotated[str, Depends(known_joint)]


@router.get("/joints", response_model=PosesFrame, response_model_exclude_none=True, responses=NOT_YET)
def get_joints(p: Latest) -> PosesFrame:
    """The newest frame set: the poses object of the conventions."""
    return p


@router.get("/joints/{name}", response_model=JointReading, response_model_exclude_none=True,
            responses={**UNKNOWN_JOINT, **NOT_YET})
def get_joint(name: Joint, p: Latest) -> JointReading:
    for j in p.joints:
        if j.name == name:
            return JointReading(frame=p.frame, timestamp=p.timestamp, joint=j)
    raise HTTPException(404, f"joint {name!r} was not measured in the newest frame set ({p.frame}): "
                             "no camera saw its tag")


@router.get("/joints/{name}/history", response_model=JointHistory,
            responses={404: problem("unknown joint")})
def get_history(ctx: Ctx, name: Joint,
                window_s: Annotated[float, Query(gt=0, description="seconds back from the newest sample, at most the "
                                                 "kept history (/v1/info: history_s)")] = 10.0
                ) -> JointHistory:
    if window_s > ctx.settings.history_s:  # the kept history is the server's setting: checked here, answered as
        # FastAPI answers a parameter out of its bounds (the 422 body of the schema)
        raise RequestValidationError([{"type": "less_than_equal", "loc": ("query", "window_s"), "input": window_s,
                                       "msg": f"window_s: at most the kept history, {ctx.settings.history_s} s",
                                       "ctx": {"le": ctx.settings.history_s}}])
    rows = ctx.history.window(name, window_s)
    return JointHistory(joint=name, window_s=window_s, samples=[
        HistorySample(frame=f, timestamp=t, position_m=pos, method=method, views=list(views),
                      reprojection_error_px=err) for f, t, pos, method, views, err in rows])


@router.get("/arm", response_model=ArmReading,
            responses={404: problem("no arm configured: the scene has no 'arm' block"),
                       503: problem("no arm fit yet: no camera has seen the arm's joint tags")})
def get_arm(ctx: Ctx) -> ArmReading:
    """The arm's newest fit: joint angles (rad) and their standard deviations, RMS (px),
    end-effector pose (tracker/arm/fit.py: arm_block), with its frame and timestamp."""
    if ctx.service.scene.arm is None:
        raise HTTPException(404, "no arm configured: the scene has no 'arm' block (URDF, base_link, tip_link, "
                                 "tag mounts)")
    p = ctx.newest_arm
    if p is None:
        raise HTTPException(503, "no arm fit yet: no camera has seen the arm's joint tags")
    return ArmReading(frame=p.frame, timestamp=p.timestamp, **dict(p.arm))

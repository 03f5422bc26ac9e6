"""``GET /api/analysis/tables``: the paper's Tables I and II, as ``exoworlds tables --json``."""

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel

from app.server.api.schemas import errors
from app.server.deps import RedactorDep
from app.server.persistence import ConflictError
from exo_core.study.analysis import build_tables
from exo_core.study.paper import WALKING_SPEED_M_S

router = APIRouter(tags=["analysis"])


class TablesOut(BaseModel):
    conditions: dict[str, Any]
    table1: list[dict[str, Any]]
    table2: list[dict[str, Any]]


@router.get("/api/analysis/tables", response_model=TablesOut, responses=errors(409, 422))
def tables(
    redactor: RedactorDep,
    body: Literal["paper_subject", "paper_fit"] = "paper_subject",
    drag: Literal["paper", "passive"] = "paper",
    speed_m_s: Annotated[float, Query(description="walking speed, 0.3 to 1.5 m/s")] = (
        WALKING_SPEED_M_S
    ),
) -> TablesOut:
    """Both tables beside the paper's; withheld during a blinded trial (they list every
    world's parameters and torque parts, against which the totals could be matched)."""
    if redactor.blinded:
        raise ConflictError(
            "the reference tables list every world's parameters; they are withheld while "
            "a blinded trial is on"
        )
    return TablesOut(**build_tables(body, None, speed_m_s, drag))

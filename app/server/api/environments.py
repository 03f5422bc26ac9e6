"""The world catalogue: the eight presets and the custom worlds an operator defines."""

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response, status
from pydantic import BaseModel, Field

from app.server.api.schemas import (
    PAGE_MAX,
    CheckedNumber,
    EnvironmentOut,
    Limit,
    Model,
    Offset,
    Text,
    errors,
)
from app.server.deps import RedactorDep, RuntimeDep, StoreDep
from app.server.persistence import ConflictError, NotFoundError
from exo_core.model.environments import PRESETS
from exo_core.model.gait import SPEED_MAX_M_S, SPEED_MIN_M_S
from exo_core.rig.rig import BODY_WEIGHT_SUPPORT_RANGE

router = APIRouter(tags=["environments"])


class EnvironmentIn(Model):
    """A custom world; the ranges are checked by the core (g 0-50, rho 0-3000, mu > 0)."""

    name: Text = Field(description="display name, 1-60 characters; the slug derives from it")
    g: CheckedNumber = Field(description="gravitational acceleration, m/s^2, 0 to 50")
    rho: CheckedNumber = Field(description="fluid density, kg/m^3, 0 to 3000")
    mu: CheckedNumber = Field(description="dynamic viscosity, 1e-6 to 1e5 Pa s")
    slug: Text | None = Field(None, description="a-z, 0-9 and _; default derived from name")


@router.get("/api/environments", response_model=list[EnvironmentOut], responses=errors())
def list_environments(
    store: StoreDep, redactor: RedactorDep, limit: Limit = PAGE_MAX, offset: Offset = 0
) -> list[EnvironmentOut]:
    """The presets, then the custom worlds in the order they were defined, a page at a time."""
    presets = list(PRESETS.values())[offset : offset + limit]
    custom_offset = max(0, offset - len(PRESETS))
    custom = store.list_worlds(limit=limit - len(presets), offset=custom_offset)
    worlds = [*presets, *(record.to_environment() for record in custom)]
    return [EnvironmentOut(**redactor.environment(env)) for env in worlds]


@router.get("/api/environments/{slug}", response_model=EnvironmentOut, responses=errors(404))
def get_environment(slug: str, runtime: RuntimeDep) -> EnvironmentOut:
    return EnvironmentOut(**runtime.redactor.environment(runtime.resolve_world(slug)))


class JointPair(BaseModel):
    hip: float
    knee: float


class FeasibilityOut(BaseModel):
    """How much of a world the actuators render at a speed and support, predicted from
    the controller's own estimates over the gait cycle (torques in Nm)."""

    environment: str
    walking_speed_m_s: float
    body_weight_support: float
    margin: float = Field(description="the share of each limit kept free (0.1: 10 %)")
    a_max: float = Field(description="the largest intensity within the limits, 0 to 1")
    feasible: bool = Field(description="false: not even the transparent robot fits")
    binding: Literal["motor", "rendered", "lift", "none"] = Field(
        description="what sets a_max: the motor or the rendered torque's limit, the leg's "
        "buoyant lift (more floats the knee into hyperextension), or none (all of it fits)"
    )
    motor_peak_full: JointPair = Field(description="peak motor command at intensity 1")
    motor_peak_at_max: JointPair = Field(description="peak motor command at a_max")
    rendered_peak_full: JointPair = Field(description="peak rendered torque at intensity 1")
    rendered_peak_at_max: JointPair = Field(description="peak rendered torque at a_max")
    motor_limit: JointPair = Field(description="the safety supervisor's torque limits")
    render_limit: JointPair = Field(
        description="where the controller's soft limit starts to bend the rendered torque"
    )


@router.get(
    "/api/environments/{slug}/feasibility",
    response_model=FeasibilityOut,
    responses=errors(404, 409),
)
def get_feasibility(
    slug: str,
    runtime: RuntimeDep,
    speed_m_s: Annotated[
        float | None,
        Query(ge=SPEED_MIN_M_S, le=SPEED_MAX_M_S, description="default: the current speed"),
    ] = None,
    support: Annotated[
        float | None,
        Query(
            ge=BODY_WEIGHT_SUPPORT_RANGE[0],
            le=BODY_WEIGHT_SUPPORT_RANGE[1],
            description="body-weight support; default: the current one",
        ),
    ] = None,
) -> FeasibilityOut:
    """The world's a_max and its predicted peaks at intensity 1 and at a_max."""
    if runtime.redactor.blinded:
        # A world's a_max and peaks are its parameters in other units.
        raise ConflictError(
            "feasibility is not given during a blinded trial; ask after the session"
        )
    env = runtime.resolve_world(slug)
    return FeasibilityOut(**runtime.feasibility(env, speed_m_s, support).to_dict())


@router.post(
    "/api/environments",
    response_model=EnvironmentOut,
    status_code=status.HTTP_201_CREATED,
    responses=errors(409, 422),
)
def create_environment(body: EnvironmentIn, store: StoreDep, redactor: RedactorDep):
    record = store.add_world(body.name, body.g, body.rho, body.mu, slug=body.slug)
    return EnvironmentOut(**redactor.environment(record.to_environment()))


@router.delete(
    "/api/environments/{slug}",
    status_code=status.HTTP_204_NO_CONTENT,
    response_class=Response,
    responses=errors(404, 409),
)
def delete_environment(slug: str, runtime: RuntimeDep) -> Response:
    if runtime.redactor.blinded:
        # Which world is on, or offered, would show in why a deletion is refused.
        raise ConflictError(
            "worlds cannot be deleted during a blinded trial; delete it after the session"
        )
    env = runtime.resolve_world(slug)  # 404 for unknown slugs, before the preset check
    if env.preset:
        raise ConflictError(f"{slug!r} is a preset world; presets cannot be deleted")
    if runtime.world.slug == slug:
        raise ConflictError(
            f"world {slug!r} is being rendered; switch to another world before deleting it"
        )
    if not runtime.store.delete_world(slug):
        raise NotFoundError(f"no custom world has slug {slug!r}")
    return Response(status_code=status.HTTP_204_NO_CONTENT)

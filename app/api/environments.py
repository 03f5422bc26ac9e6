"""The world catalogue: the eight presets and the custom worlds an operator defines."""

from fastapi import APIRouter, Response, status
from pydantic import Field

from app.api.schemas import PAGE_MAX, EnvironmentOut, Limit, Model, Offset, Text, errors
from app.deps import RedactorDep, RuntimeDep, StoreDep
from app.persistence import ConflictError, NotFoundError
from exo_core.environments import PRESETS

router = APIRouter(tags=["environments"])


class EnvironmentIn(Model):
    """A custom world; the ranges are checked by the core (g 0-50, rho 0-3000, mu > 0)."""

    name: Text = Field(description="display name, 1-60 characters; the slug derives from it")
    g: float = Field(description="gravitational acceleration, m/s^2, 0 to 50")
    rho: float = Field(description="fluid density, kg/m^3, 0 to 3000")
    mu: float = Field(description="dynamic viscosity, 1e-6 to 1e5 Pa s")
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

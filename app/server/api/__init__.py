"""REST and WebSocket routes: one thin ``APIRouter`` module per resource.

Pydantic models live only here, at the boundary; routes convert them explicitly to the
core's dataclasses and the store's arguments, and build responses from redacted views.
"""

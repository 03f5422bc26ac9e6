"""The viewer's scene graph: what each node is, where it sits, and how it moves.

Scene axes: x forward (walking direction), y lateral (the camera sits on -y, the side
the exoskeleton's links are on), z up, floor at z = 0. A snapshot's positions (x
forward, y up, relative to the hip) map to (x, 0, HIP_Z + y). The leg is a kinematic
tree: the thigh frame turns about y by the hip angle and carries the knee frame, which
turns by the knee angle, so a frame moves the whole leg with two rotations
(angle convention: :mod:`exo_core.model.kinematics`).
"""

import math
from typing import Any

import numpy as np
import viser

from app.viewer.looks import NEUTRAL, RGB, WorldLook, sky_image
from exo_core.model import kinematics
from exo_core.model.body import LegModel

# Torque bars: horizontal, one row per part, in a fixed panel behind the leg (x < 0)
# where its swing never reaches; the hip's rows at hip height, the knee's below them.
BAR_M_PER_NM = 0.01
BAR_MAX_M = 0.25  # 25 Nm; the label still gives the true value beyond
BAR_ZERO_X = -0.8
BAR_ROW_M = 0.065
BAR_THICKNESS_M = 0.045
BAR_LABEL_M = 0.05  # a row label's height, under the row's: labels never overlap
BAR_GROUP_GAP_M = 0.09  # between the hip's last row and the knee's title
# Every term of the torque the robot applies (tau_ref, Eq. 6), so the rows add up to the
# total: the world's loads rendered against the leg (-G, -B, -D), the leg's own weight
# and air drag cancelled (+W), the ground reaction cancelled (-GRF), and what the soft
# limit cut from a world beyond the actuators.
BAR_COMPONENTS: tuple[tuple[str, str, RGB], ...] = (
    ("gravity", "−G", (60, 100, 220)),
    ("buoyancy", "−B", (30, 170, 160)),
    ("drag", "−D", (235, 130, 30)),
    ("air", "+W", (120, 120, 120)),
    ("grf", "−GRF", (140, 90, 40)),
    ("cut", "limit", (200, 40, 40)),
    ("total", "= total", (190, 30, 110)),
)
BAR_MIN_M = 0.003
_BAR_ROW = {key: i for i, (key, _, _) in enumerate(BAR_COMPONENTS)}
_BAR_SHORT = {key: short for key, short, _ in BAR_COMPONENTS}
_BAR_COLOUR = {key: colour for key, _, colour in BAR_COMPONENTS}
# A unit cube centred on the origin, for the batched bars.
_UNIT_BOX_VERTICES = np.array(
    [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float32
)
_UNIT_BOX_FACES = np.array(
    [
        (0, 1, 3),
        (0, 3, 2),
        (4, 6, 7),
        (4, 7, 5),
        (0, 4, 5),
        (0, 5, 1),
        (2, 3, 7),
        (2, 7, 6),
        (0, 2, 6),
        (0, 6, 4),
        (1, 5, 7),
        (1, 7, 3),
    ],
    dtype=np.uint32,
)
# Label text changes every frame; at 30 Hz the digits only flicker, at 5 Hz they read.
LABEL_EVERY_N_UPDATES = 6
# Changes smaller than these are not sent: none shows at the viewer's scale (a 0.1 degree
# turn moves the ankle under 2 mm, a pixel is about 3 mm), and a leg at rest, whose
# sensors' noise moves every number a little, then sends nothing, so viser's client
# draws nothing either. A label shows one decimal.
ANGLE_STEP_RAD = math.radians(0.1)
POSITION_STEP_M = 0.001
BAR_STEP_NM = 0.1
LABEL_STEP_NM = 0.1

SKIN: RGB = (226, 176, 146)
FRAME_METAL: RGB = (120, 128, 140)
FRAME_DARK: RGB = (52, 58, 70)
CUFF: RGB = (40, 64, 120)
TARGET: RGB = (30, 170, 70)
ACTUAL: RGB = (220, 40, 40)
FOOT = (0.22, 0.09, 0.06)  # length, width, height (m)


def _about_y(angle: float) -> tuple[float, float, float, float]:
    """Quaternion (wxyz) turning a downward segment forward by ``angle`` (the leg's sense).

    A frame's -z turned by +angle must point along (sin a, 0, -cos a): that is a turn of
    -angle about +y.
    """
    return (math.cos(angle / 2.0), 0.0, -math.sin(angle / 2.0), 0.0)


_AXIS_Y = (math.cos(math.pi / 4), -math.sin(math.pi / 4), 0.0, 0.0)  # cylinder axis z -> y


class Scene:
    """Builds the nodes once, then moves, sizes and recolours them per frame."""

    def __init__(self, server: viser.ViserServer, leg: LegModel, stride_theta: np.ndarray):
        self._server = server
        self._look: WorldLook | None = None
        self._updates = 0
        # What was last sent of each moving part (angles, marker positions, bar and label
        # values), to leave out what would not show.
        self._sent: dict[Any, Any] = {}
        l1, l2 = leg.thigh_length_m, leg.shank_length_m
        self.hip_z = l1 + l2 + FOOT[2] + 0.04
        # The hip's rows centred at the hip; the knee's below them, near the knee but
        # clear of the hip's (seven rows a joint are taller than the thigh is long).
        span = len(BAR_COMPONENTS) * BAR_ROW_M
        knee_z = self.hip_z - max(l1, span + BAR_GROUP_GAP_M)
        self._bar_rows = {
            joint: [
                centre + ((len(BAR_COMPONENTS) - 1) / 2 - i) * BAR_ROW_M
                for i in range(len(BAR_COMPONENTS))
            ]
            for joint, centre in (("hip", self.hip_z), ("knee", knee_z))
        }
        self._camera()
        self._add_world()
        self._add_leg(leg)
        self._add_markers(leg, stride_theta)
        self._add_bars()
        self._add_gui()

    def _camera(self) -> None:
        # A side view from the exoskeleton's side with a narrow field of view (little
        # perspective, so angles read true), aimed right of the scene's centre: the GUI
        # panel floats over the right of the view, and the scene keeps the left.
        camera = self._server.initial_camera
        camera.fov = math.radians(40.0)
        camera.look_at = (0.12, 0.0, 0.62)
        camera.position = (0.7, -3.4, 0.95)
        camera.up = (0.0, 0.0, 1.0)

    def _add_world(self) -> None:
        scene, hz = self._server.scene, self.hip_z
        scene.add_grid(
            "/world/floor", width=3.0, height=1.6, cell_size=0.1, section_size=0.5, plane="xy"
        )
        self._ground = scene.add_box(
            "/world/ground",
            color=NEUTRAL.ground,
            dimensions=(3.0, 1.6, 0.02),
            position=(0.0, 0.0, -0.011),
        )
        height = hz + 0.2
        self._fluid = scene.add_box(
            "/world/fluid",
            color=(255, 255, 255),
            dimensions=(1.2, 0.7, height),
            opacity=0.3,
            position=(0.12, 0.0, height / 2.0),
            visible=False,
            cast_shadow=False,
            receive_shadow=False,
        )
        self._label = scene.add_label(
            "/world/label",
            NEUTRAL.label,
            position=(0.12, 0.0, hz + 0.3),
            anchor="bottom-center",
            font_screen_scale=1.8,
        )

    def _add_leg(self, leg: LegModel) -> None:
        """Thigh and shank as cylinders of the leg model's radii, the foot, the
        exoskeleton's links and joints on the camera's side, and a cuff on each segment."""
        scene = self._server.scene
        l1, l2, r1, r2 = leg.thigh_length_m, leg.shank_length_m, leg.r1, leg.r2
        exo_y = -(max(r1, r2) + 0.04)
        scene.add_frame("/leg", show_axes=False, position=(0.0, 0.0, self.hip_z))
        scene.add_cylinder(
            "/leg/hip_joint",
            radius=0.055,
            height=0.05,
            color=FRAME_DARK,
            wxyz=_AXIS_Y,
            position=(0.0, exo_y - 0.02, 0.0),
        )
        thigh = "/leg/thigh_frame"
        knee = f"{thigh}/knee_frame"
        self._thigh = scene.add_frame(thigh, show_axes=False)
        self._knee = scene.add_frame(knee, show_axes=False, position=(0.0, 0.0, -l1))
        for frame, length, radius in ((thigh, l1, r1), (knee, l2, r2)):
            segment = "thigh" if frame == thigh else "shank"
            scene.add_cylinder(
                f"{frame}/{segment}",
                radius=radius,
                height=length,
                color=SKIN,
                position=(0.0, 0.0, -length / 2.0),
            )
            scene.add_cylinder(
                f"{frame}/cuff",
                radius=radius + 0.008,
                height=0.07,
                color=CUFF,
                position=(0.0, 0.0, -0.55 * length),
            )
            scene.add_box(
                f"{frame}/exo_link",
                color=FRAME_METAL,
                dimensions=(0.04, 0.018, length),
                position=(0.0, exo_y, -length / 2.0),
            )
        scene.add_cylinder(
            f"{knee}/knee_joint",
            radius=0.045,
            height=0.05,
            color=FRAME_DARK,
            wxyz=_AXIS_Y,
            position=(0.0, exo_y - 0.02, 0.0),
        )
        scene.add_box(
            f"{knee}/foot",
            color=SKIN,
            dimensions=FOOT,
            position=(0.06, 0.0, -l2 - FOOT[2] / 2.0),
        )

    def _add_markers(self, leg: LegModel, stride_theta: np.ndarray) -> None:
        """The subject's visual feedback: target (green), actual (red), the stride's path.

        Drawn in front of the exoskeleton's links (toward the camera), so that neither
        the leg nor the frame ever hides them.
        """
        scene, hz = self._server.scene, self.hip_z
        front = -(max(leg.r1, leg.r2) + 0.1)
        path = kinematics.ankle_positions(leg.thigh_length_m, leg.shank_length_m, stride_theta)
        ends = np.stack([path, np.roll(path, -1, axis=0)], axis=1)  # a closed loop
        segments = np.zeros((len(path), 2, 3))
        segments[..., 0], segments[..., 2] = ends[..., 0], hz + ends[..., 1]
        segments[..., 1] = front
        scene.add_line_segments("/markers/target_path", segments, TARGET, thickness=0.006)
        # The target is the larger sphere and the actual ankle sits in front of it, so the
        # red inside the green shows how well the target is followed. Both are opaque: a
        # translucent sphere would vanish behind a fluid's (translucent) volume.
        self._target = scene.add_icosphere(
            "/markers/target", radius=0.042, color=TARGET, position=(0.0, front, 0.0)
        )
        self._actual = scene.add_icosphere(
            "/markers/actual", radius=0.024, color=ACTUAL, position=(0.0, front - 0.03, 0.0)
        )
        self._marker_y = (front, front - 0.03)

    def _add_bars(self) -> None:
        """Two batched-box nodes, the world's parts and the totals: a frame then sizes all
        bars with two arrays per node, where a node per bar would cost 16 updates."""
        scene = self._server.scene
        label_x = BAR_ZERO_X - BAR_MAX_M - 0.03
        self._labels: dict[tuple[str, str], Any] = {}
        for joint, rows in self._bar_rows.items():
            scene.add_label(
                f"/bars/{joint}/title",
                f"{joint} torque (Nm)",
                anchor="bottom-center",
                position=(BAR_ZERO_X, 0.0, rows[0] + 0.03),
                font_size_mode="scene",
                font_scene_height=BAR_LABEL_M,
            )
            scene.add_box(
                f"/bars/{joint}/zero",
                color=(70, 70, 70),
                dimensions=(0.004, 0.01, len(rows) * BAR_ROW_M),
                position=(BAR_ZERO_X, 0.0, sum(rows) / len(rows)),
            )
            for (key, short, _), z in zip(BAR_COMPONENTS, rows, strict=True):
                self._labels[(joint, key)] = scene.add_label(
                    f"/bars/{joint}/{key}_label",
                    short,
                    anchor="center-right",
                    position=(label_x, 0.0, z),
                    # Sized in the scene, like the rows: seven a joint never overlap,
                    # however far the camera is.
                    font_size_mode="scene",
                    font_scene_height=BAR_LABEL_M,
                )
        parts = [(j, k) for j in self._bar_rows for k, _, _ in BAR_COMPONENTS if k != "total"]
        totals = [(j, "total") for j in self._bar_rows]
        self._bar_nodes = {}
        for name, keys in (("parts", parts), ("totals", totals)):
            positions, scales = self._bar_transforms(keys, {})
            node = scene.add_batched_meshes_simple(
                f"/bars/{name}",
                _UNIT_BOX_VERTICES,
                _UNIT_BOX_FACES,
                batched_wxyzs=np.tile((1.0, 0.0, 0.0, 0.0), (len(keys), 1)),
                batched_positions=positions,
                batched_scales=scales,
                batched_colors=np.array([_BAR_COLOUR[key] for _, key in keys], dtype=np.uint8),
                flat_shading=True,
                lod="off",
            )
            self._bar_nodes[name] = (node, keys)

    def _bar_transforms(
        self, keys: list[tuple[str, str]], values: dict[tuple[str, str], float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Centres and sizes (n, 3) of unit boxes spanning the zero line to each value."""
        positions = np.zeros((len(keys), 3), dtype=np.float32)
        scales = np.empty((len(keys), 3), dtype=np.float32)
        for i, (joint, key) in enumerate(keys):
            value = values.get((joint, key), 0.0)
            length = max(-BAR_MAX_M, min(BAR_MAX_M, value * BAR_M_PER_NM))
            positions[i] = (BAR_ZERO_X + length / 2.0, 0.0, self._bar_rows[joint][_BAR_ROW[key]])
            scales[i] = (max(abs(length), BAR_MIN_M), 0.03, BAR_THICKNESS_M)
        return positions, scales

    def _add_gui(self) -> None:
        gui = self._server.gui
        self._status = gui.add_markdown("**World:** hidden")
        swatches = "".join(
            f'<span style="display:inline-block;width:10px;height:10px;margin:0 3px 0 8px;'
            f'background:rgb{colour}"></span>{name}'
            for name, _, colour in BAR_COMPONENTS
        )
        gui.add_html(
            f'<div style="font-size:12px;line-height:1.6">Torque bars, Nm (right = positive;'
            f" the terms of the torque the robot applies, which add up to the total,"
            f" tau_ref):<br>{swatches}<br>"
            '<span style="color:rgb(30,170,70)">&#9679;</span> ankle target &nbsp; '
            '<span style="color:rgb(220,40,40)">&#9679;</span> actual ankle</div>'
        )
        x_scale = {"x": {"time": False}}
        # A static legend: the live read-out under the cursor means nothing at 10 Hz.
        legend = {"live": False}

        def series(*lines: tuple[str, str, bool]) -> tuple[dict[str, Any], ...]:
            return (
                {"label": "t (s)"},
                *(
                    {"label": label, "stroke": stroke, "width": 2, "dash": [6, 4] if dashed else []}
                    for label, stroke, dashed in lines
                ),
            )

        def empty(n: int) -> tuple[np.ndarray, ...]:
            return tuple(np.zeros(2) for _ in range(n))

        blue, red, green = "#1f5fbf", "#c0392b", "#1e9e46"
        self._hip_plot = gui.add_uplot(
            empty(3),
            series(("hip", blue, False), ("target", green, True)),
            title="Hip angle (deg)",
            scales=x_scale,
            legend=legend,
            aspect=2.2,
        )
        self._knee_plot = gui.add_uplot(
            empty(3),
            series(("knee", blue, False), ("target", green, True)),
            title="Knee angle (deg)",
            scales=x_scale,
            legend=legend,
            aspect=2.2,
        )
        self._torque_plot = gui.add_uplot(
            empty(5),
            series(
                ("hip tau_int", blue, False),
                ("knee tau_int", red, False),
                ("hip tau_ref", blue, True),
                ("knee tau_ref", red, True),
            ),
            title="tau_int against tau_ref (Nm)",
            scales=x_scale,
            legend=legend,
            aspect=1.8,
        )

    # -- per frame ------------------------------------------------------------------

    def show_world(self, look: WorldLook) -> None:
        """Recolour for ``look``; only a change of world sends anything."""
        if look == self._look:
            return
        self._look = look
        self._label.text = look.label
        # Colours are set even for a hidden volume, so none of a former world lingers
        # in the scene a client holds.
        self._fluid.visible = look.fluid is not None
        self._fluid.color = look.fluid or NEUTRAL.ground
        self._fluid.opacity = look.fluid_opacity or 0.3
        self._ground.color = look.ground
        self._server.scene.set_background_image(sky_image(look))

    def update(self, view: dict[str, Any]) -> None:
        """Move the leg and markers and size the bars from one (redacted) snapshot."""
        hip, knee = view["theta"]
        if hip is not None and knee is not None:
            if self._moved("hip", (hip,), ANGLE_STEP_RAD):
                self._thigh.wxyz = _about_y(hip)
            if self._moved("knee", (knee,), ANGLE_STEP_RAD):
                self._knee.wxyz = _about_y(knee)
        markers = (self._target, self._actual)
        keys = ("ankle_target_m", "ankle_actual_m")
        for marker, key, y in zip(markers, keys, self._marker_y, strict=True):
            x, up = view[key]
            if x is not None and up is not None and self._moved(key, (x, up), POSITION_STEP_M):
                marker.position = (x, y, self.hip_z + up)
        values = {}
        for j, joint in enumerate(("hip", "knee")):
            values.update(_bar_values(joint, j, view))
        self._show_bars(values, relabel=self._updates % LABEL_EVERY_N_UPDATES == 0)
        self._updates += 1
        world = "hidden (blinded trial)" if view["blinded"] else self._label.text
        # Out of ACTIVE the drives apply nothing, whatever the subject's legs do.
        activity = (
            "rig stopped"
            if not view["rig_alive"]
            else "drives off"
            if view["safety_state"] != "active"
            else "walking"
            if view["walking"]
            else "standing"
        )
        status = f"**World:** {world}  \n**Safety:** {view['safety_state']} &middot; {activity}"
        if view["operator_blind"]:
            status += "  \n**Operator blind:** torques and angles withheld"
        if self._status.content != status:
            self._status.content = status

    def _moved(self, key: Any, value: tuple[float, ...], step: float) -> bool:
        """Whether ``value`` is at least ``step`` from what was last sent under ``key`` (or
        nothing was); if so it counts as sent."""
        sent = self._sent.get(key)
        if (
            sent is not None
            and len(sent) == len(value)
            and all(abs(a - b) < step for a, b in zip(value, sent, strict=True))
        ):
            return False
        self._sent[key] = value
        return True

    def _show_bars(self, values: dict[tuple[str, str], float], *, relabel: bool) -> None:
        """Size the bars; a group the view withholds (the parts, while blinded) is hidden."""
        for name, (node, keys) in self._bar_nodes.items():
            shown = any(key in values for key in keys)
            if node.visible != shown:
                node.visible = shown
                for key in keys:
                    self._labels[key].visible = shown
                    if not shown:  # no former value stays behind in a hidden label
                        self._labels[key].text = _BAR_SHORT[key[1]]
                        self._sent.pop(("label", key), None)
            if not shown:
                continue
            row = tuple(values.get(key, 0.0) for key in keys)
            if self._moved(("bars", name), row, BAR_STEP_NM):
                node.batched_positions, node.batched_scales = self._bar_transforms(keys, values)
        if relabel:
            for (joint, key), value in values.items():
                if self._moved(("label", (joint, key)), (value,), LABEL_STEP_NM):
                    # Rounded first, so that -0.04 Nm reads +0.0, not -0.0.
                    shown = round(value, 1) + 0.0
                    self._labels[(joint, key)].text = f"{_BAR_SHORT[key]} {shown:+.1f}"

    def plot(self, history: np.ndarray) -> None:
        """Redraw the plots from rows (t, hip, hip target, knee, knee target, tau_int hip,
        tau_int knee, tau_ref hip, tau_ref knee); angles in rad, shown in degrees."""
        if len(history) < 2:
            return
        t = history[:, 0] - history[-1, 0]
        deg = np.degrees(history[:, 1:5])
        self._hip_plot.data = (t, deg[:, 0], deg[:, 1])
        self._knee_plot.data = (t, deg[:, 2], deg[:, 3])
        self._torque_plot.data = (t, *history[:, 5:9].T)

    # -- read back for the API ------------------------------------------------------

    @property
    def world_label(self) -> str:
        return self._label.text

    def nodes(self) -> list[dict[str, Any]]:
        """Every node of the scene as viser holds it now: name, visibility, position
        (relative to its parent), colour and text."""
        out = []
        for name in NODE_NAMES:
            handle = self._server.scene.get_handle_by_name(name)
            if handle is None:
                continue
            colour = getattr(handle, "color", None)
            out.append(
                {
                    "name": name,
                    "visible": bool(handle.visible),
                    "position": [float(v) for v in handle.position],
                    "color": None if colour is None else [int(c) for c in np.ravel(colour)],
                    "text": getattr(handle, "text", None),
                }
            )
        return out


def _bar_values(joint: str, j: int, view: dict[str, Any]) -> dict[tuple[str, str], float]:
    """Joint ``j``'s bar values from a view: each term with the sign it enters tau_ref
    with; none of the parts where the view withholds them (a blinded trial). Out of
    ACTIVE the drives pass no controller torque: the total is what they still apply (the
    stop's ramp), and no term is shown."""
    if view["safety_state"] != "active":
        motor = view["tau_motor"][j]
        return {} if motor is None else {(joint, "total"): motor}
    total = view["tau_ref"][j]
    out = {} if total is None else {(joint, "total"): total}
    parts = [view[key] for key in ("gravity", "buoyancy", "drag", "air", "grf")]
    if total is None or any(pair is None or pair[j] is None for pair in parts):
        return out
    gravity, buoyancy, drag, air, grf = (pair[j] for pair in parts)
    terms = {"gravity": -gravity, "buoyancy": -buoyancy, "drag": -drag, "air": air, "grf": -grf}
    terms["cut"] = total - sum(terms.values())
    out.update({(joint, key): value for key, value in terms.items()})
    return out


_LEG = "/leg/thigh_frame"
NODE_NAMES: tuple[str, ...] = (
    "/world/floor",
    "/world/ground",
    "/world/fluid",
    "/world/label",
    "/leg",
    "/leg/hip_joint",
    f"{_LEG}/thigh",
    f"{_LEG}/cuff",
    f"{_LEG}/exo_link",
    f"{_LEG}/knee_frame/knee_joint",
    f"{_LEG}/knee_frame/shank",
    f"{_LEG}/knee_frame/cuff",
    f"{_LEG}/knee_frame/exo_link",
    f"{_LEG}/knee_frame/foot",
    "/markers/target_path",
    "/markers/target",
    "/markers/actual",
    "/bars/parts",
    "/bars/totals",
    *(f"/bars/{joint}/{key}_label" for joint in ("hip", "knee") for key, _, _ in BAR_COMPONENTS),
)

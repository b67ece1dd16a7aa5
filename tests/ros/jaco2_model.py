"""The fake Jaco2's physics-free model: its kinematics, limits, and the TRUE world
its simulated camera sees. No ROS in here (fake_jaco2.py is the ROS node), so
tests can import it.

Units are in the names: *_deg degrees, *_rad radians, *_m metres, *_px pixels.
Frames are named `a_from_b`: a 4x4 homogeneous transform taking points in frame
b to frame a (p_a = a_from_b @ p_b).

Facts from /work/shared/reference/jaco2.md (Kinova j2n6s300, 60-degree wrist).
"""
import math

import numpy as np

# ---------------------------------------------------------------------------
# Arm facts
# ---------------------------------------------------------------------------
ARM_JOINTS = 6
FINGERS = 3

# Kinova's "Home" (from its MoveIt configuration), actuator angles.
HOME_DEG = (275.29, 167.58, 57.41, 240.82, 82.84, 75.82)

# Actuator position limits (None: continuous, reported multi-turn).
POSITION_LIMITS_DEG = (None, (47.0, 313.0), (19.0, 341.0), None, None, None)
# Maximum actuator speeds.
VELOCITY_LIMITS_DEG_S = (36.0, 36.0, 36.0, 48.0, 48.0, 48.0)

# Fingers: Kinova position units, 0 = open; kinova_arm.cpp publishes them in
# joint_state as units * 80/6800 degrees (Jaco v2 fingers) in radians.
FINGER_MAX_UNITS = 6800.0
FINGER_DEG_PER_UNIT = 80.0 / 6800.0

# Classic DH (T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)), theta_i = sign_i*q_i + offset_i.
# d3 is -e2 = -0.0098 as in Kinova's driver and Corke's model (the paper prints +0.0098,
# which puts the tool up to 19.6 mm away from Kinova's URDF tool frame).
_D1, _D2, _D3, _D4, _D5, _D6, _E2 = 0.2755, 0.4100, 0.2073, 0.0741, 0.0741, 0.1600, 0.0098
_AA = math.radians(30.0)
_K = math.sin(_AA) / math.sin(2 * _AA)
_D4B = _D3 + _K * _D4
_D5B = _K * (_D4 + _D5)
_D6B = _K * _D5 + _D6
#         alpha_rad      a_m   d_m      sign  offset_rad
DH_TABLE = (
    (math.pi / 2, 0.0, _D1, -1, 0.0),
    (math.pi, _D2, 0.0, +1, -math.pi / 2),
    (math.pi / 2, 0.0, -_E2, +1, +math.pi / 2),
    (math.pi / 3, 0.0, -_D4B, +1, 0.0),
    (math.pi / 3, 0.0, -_D5B, +1, -math.pi),
    (math.pi, 0.0, -_D6B, +1, +math.pi / 2),
)


def _dh(alpha, a, d, theta):
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def base_from_links(angles_deg):
    """[base_from_link_1, ..., base_from_link_6 (= base_from_tool)] for actuator angles."""
    transform = np.eye(4)
    out = []
    for (alpha, a, d, sign, offset), q_deg in zip(DH_TABLE, angles_deg):
        transform = transform @ _dh(alpha, a, d, sign * math.radians(q_deg) + offset)
        out.append(transform)
    return out


def base_from_tool(angles_deg):
    return base_from_links(angles_deg)[-1]


def solve_tool_down(position_m, start_deg, iterations=400):
    """Actuator angles that put the tool at position_m with tool z pointing down
    (rotation about z left free), found by damped least squares from start_deg.
    For tests: the fake itself never needs inverse kinematics."""
    target = np.asarray(position_m, float)
    down = np.array([0.0, 0.0, -1.0])

    def residual(q_deg):
        t = base_from_tool(q_deg)
        return np.r_[target - t[:3, 3], 0.2 * np.cross(t[:3, 2], down)]

    q_deg = np.array(start_deg, float)
    for _ in range(iterations):
        err = residual(q_deg)
        if np.linalg.norm(err) < 1e-9:
            break
        jac = np.zeros((6, 6))
        step_rad = 1e-6
        for j in range(6):
            dq = q_deg.copy()
            dq[j] += math.degrees(step_rad)
            jac[:, j] = (err - residual(dq)) / step_rad
        delta_deg = np.degrees(np.linalg.solve(jac.T @ jac + 1e-4 * np.eye(6), jac.T @ err))
        largest = np.abs(delta_deg).max()
        if largest > 3.0:
            delta_deg *= 3.0 / largest
        q_deg += delta_deg
    if np.linalg.norm(residual(q_deg)) > 1e-6:
        raise ValueError("no tool-down solution for %s from %s" % (position_m, start_deg))
    return q_deg


# ---------------------------------------------------------------------------
# The TRUE world of the simulated camera (never published: the consumer must
# calibrate it). Change it here, or with fake_jaco2.py --camera-position/--camera-look-at.
# ---------------------------------------------------------------------------
IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX = 640, 480

# What the camera's camera_info says (its nominal calibration).
NOMINAL_K = ((600.0, 0.0, 320.0),
             (0.0, 600.0, 240.0),
             (0.0, 0.0, 1.0))
# What the rendering really uses (a real lens is never exactly its data sheet).
TRUE_K = ((604.5, 0.0, 322.6),
          (0.0, 603.2, 237.9),
          (0.0, 0.0, 1.0))

# Camera on a stand in front of the arm, about 0.6 m from the task, looking at it.
CAMERA_POSITION_M = (0.02, -0.85, 0.40)   # in the arm's base frame
CAMERA_LOOK_AT_M = (0.03, -0.25, 0.31)    # in the arm's base frame

# AprilTag tag36h11 id 0. Its "size" is the edge of the black square (8 of the
# tag's 10 cells: the outer ring of cells is white). 3 cm black square: 3.75 mm cells.
TAG_ID = 0
TAG_SIZE_M = 0.03
TAG_CELLS_BLACK = 8          # black square incl. its 1-cell black border
TAG_CELLS_WITH_WHITE = 10    # plus the 1-cell white border
TAG_PLATE_M = TAG_SIZE_M * TAG_CELLS_WITH_WHITE / TAG_CELLS_BLACK

# Tag plate on the side of the hand: 4.5 cm out along -x of the tool frame, 10 cm
# back from the tool point along -z, facing -x tilted 30 deg towards -z.
TAG_OFFSET_IN_TOOL_M = (-0.045, 0.0, -0.10)
TAG_TILT_DEG = 30.0


def look_at(position_m, target_m, up=(0.0, 0.0, 1.0)):
    """base_from_camera for an optical frame (z forward, x right, y down in the image)."""
    position = np.asarray(position_m, float)
    z = np.asarray(target_m, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    transform = np.eye(4)
    transform[:3, 0], transform[:3, 1], transform[:3, 2], transform[:3, 3] = x, y, z, position
    return transform


def tool_from_tag_default():
    """Tag frame: origin at the tag centre, z the face's outward normal, x along the
    tag's top edge (left to right as seen from the front), y up the face as seen."""
    tilt = math.radians(TAG_TILT_DEG)
    z = np.array([-math.cos(tilt), 0.0, -math.sin(tilt)])
    x = np.array([0.0, 1.0, 0.0])
    y = np.cross(z, x)
    transform = np.eye(4)
    transform[:3, 0], transform[:3, 1], transform[:3, 2] = x, y, z
    transform[:3, 3] = TAG_OFFSET_IN_TOOL_M
    return transform


class Scene:
    """Camera and tag placement, and the projection of the tag for given TRUE angles."""

    def __init__(self, camera_position_m=CAMERA_POSITION_M, camera_look_at_m=CAMERA_LOOK_AT_M,
                 true_k=TRUE_K, tool_from_tag=None):
        self.base_from_camera = look_at(camera_position_m, camera_look_at_m)
        self.camera_from_base = np.linalg.inv(self.base_from_camera)
        self.true_k = np.array(true_k, float)
        self.tool_from_tag = tool_from_tag_default() if tool_from_tag is None else tool_from_tag

    def camera_from_tag(self, angles_deg):
        return self.camera_from_base @ base_from_tool(angles_deg) @ self.tool_from_tag

    def project(self, camera_points_m):
        """Pixel coordinates (OpenCV convention: pixel centres at integers) of
        points in the camera frame, with the TRUE intrinsics."""
        pts = np.asarray(camera_points_m, float).reshape(-1, 3)
        uvw = pts @ self.true_k.T
        return uvw[:, :2] / uvw[:, 2:3]

    def tag_corners_camera_m(self, angles_deg, half_edge_m):
        """Square corners in the camera frame: top-left, top-right, bottom-right,
        bottom-left as seen from the front (OpenCV aruco's corner order)."""
        h = half_edge_m
        corners_tag = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]]).T
        return (self.camera_from_tag(angles_deg) @ corners_tag)[:3].T

    def tag_view(self, angles_deg):
        """What the camera sees of the tag: a dict with
        visible (bool), corners_px (4x2, black square, aruco order), plate_corners_px,
        distance_m, view_angle_deg (0 = seen face-on)."""
        camera_from_tag = self.camera_from_tag(angles_deg)
        centre = camera_from_tag[:3, 3]
        normal = camera_from_tag[:3, 2]
        distance = float(np.linalg.norm(centre))
        cos_view = float(-normal @ centre / distance)
        black = self.tag_corners_camera_m(angles_deg, TAG_SIZE_M / 2)
        plate = self.tag_corners_camera_m(angles_deg, TAG_PLATE_M / 2)
        in_front = bool((plate[:, 2] > 0.05).all())
        view = {
            "distance_m": distance,
            "view_angle_deg": math.degrees(math.acos(max(-1.0, min(1.0, cos_view)))),
            "facing": cos_view > 0.0,
            "corners_px": self.project(black) if in_front else None,
            "plate_corners_px": self.project(plate) if in_front else None,
        }
        inside = False
        if in_front:
            uv = view["plate_corners_px"]
            inside = bool((uv[:, 0] >= 0).all() and (uv[:, 0] <= IMAGE_WIDTH_PX - 1).all()
                          and (uv[:, 1] >= 0).all() and (uv[:, 1] <= IMAGE_HEIGHT_PX - 1).all())
        view["in_image"] = inside
        view["visible"] = in_front and inside and view["facing"]
        return view


# ---------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------
class Renderer:
    """Draws mono8 frames of the scene: a static background, the arm's links as
    grey strokes, the tag plate (supersampled, shaded by its angle to the camera),
    then a slight blur and sensor noise."""

    SUPERSAMPLE = 4
    NOISE_GREY = 2.0
    BLUR_SIGMA_PX = 0.7

    def __init__(self, scene, seed=0):
        import cv2  # only the camera needs OpenCV
        cv2.setNumThreads(1)   # frames are small; a thread pool only competes with the node's loops
        self.cv2 = cv2
        self.scene = scene
        self.rng = np.random.default_rng(seed)
        self.background = self._make_background(np.random.default_rng(seed + 1))
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        cell_px = 16
        black = cv2.aruco.drawMarker(dictionary, TAG_ID, TAG_CELLS_BLACK * cell_px, borderBits=1)
        texture = np.full((TAG_CELLS_WITH_WHITE * cell_px,) * 2, 255, np.uint8)
        texture[cell_px:-cell_px, cell_px:-cell_px] = black
        self.texture = texture.astype(np.float32) / 255.0
        self.noise = np.empty((IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX), np.float32)

    def _make_background(self, rng):
        cv2 = self.cv2
        h, w = IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX
        rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
        image = np.repeat(95.0 + 50.0 * rows, w, axis=1).astype(np.float32)   # lit table below
        blobs = rng.normal(0.0, 1.0, (h // 16, w // 16)).astype(np.float32)
        image += 12.0 * cv2.resize(blobs, (w, h), interpolation=cv2.INTER_CUBIC)
        return image

    def render(self, angles_deg):
        """A frame (uint8 HxW) for TRUE actuator angles."""
        cv2 = self.cv2
        scene = self.scene
        image = self.background.copy()
        self._draw_links(image, angles_deg)
        view = scene.tag_view(angles_deg)
        if view["facing"] and view["plate_corners_px"] is not None:
            self._draw_tag(image, view)
        image = cv2.GaussianBlur(image, (0, 0), self.BLUR_SIGMA_PX)
        cv2.randn(self.noise, 0.0, self.NOISE_GREY)
        image += self.noise
        return np.clip(image, 0, 255).astype(np.uint8)

    def _draw_links(self, image, angles_deg):
        points = [np.array([0.0, 0.0, 0.0, 1.0])]
        points += [t[:, 3] for t in base_from_links(angles_deg)]
        camera_points = np.array([self.scene.camera_from_base @ p for p in points])[:, :3]
        for a, b in zip(camera_points[:-1], camera_points[1:]):
            if a[2] < 0.1 or b[2] < 0.1:
                continue
            uv = self.scene.project(np.array([a, b]))
            thickness = max(2, int(600 * 0.06 / ((a[2] + b[2]) / 2)))
            p1 = tuple(int(round(v)) for v in uv[0])
            p2 = tuple(int(round(v)) for v in uv[1])
            try:
                self.cv2.line(image, p1, p2, 70.0, thickness, self.cv2.LINE_AA)
            except (OverflowError, self.cv2.error):
                pass  # far outside the image

    def _draw_tag(self, image, view):
        cv2 = self.cv2
        s = self.SUPERSAMPLE
        plate_px = view["plate_corners_px"]
        x0 = int(max(0, math.floor(plate_px[:, 0].min()) - 1))
        y0 = int(max(0, math.floor(plate_px[:, 1].min()) - 1))
        x1 = int(min(IMAGE_WIDTH_PX, math.ceil(plate_px[:, 0].max()) + 2))
        y1 = int(min(IMAGE_HEIGHT_PX, math.ceil(plate_px[:, 1].max()) + 2))
        if x1 <= x0 or y1 <= y0:
            return
        n = self.texture.shape[0]
        # Texture pixel centres at integers: its edges are at -0.5 and n-0.5.
        texture_corners = np.float32([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
        # Image coordinate x -> supersampled ROI coordinate s*(x - x0 + 0.5) - 0.5.
        roi_corners = np.float32(s * (plate_px - [x0, y0] + 0.5) - 0.5)
        homography = cv2.getPerspectiveTransform(texture_corners, roi_corners)
        size = (s * (x1 - x0), s * (y1 - y0))
        shade = 0.55 + 0.45 * math.cos(math.radians(view["view_angle_deg"]))
        black_grey, white_grey = 28.0, 28.0 + 190.0 * shade
        intensity = cv2.warpPerspective(self.texture, homography, size, flags=cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        coverage = cv2.warpPerspective(np.ones_like(self.texture), homography, size,
                                       flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                       borderValue=0.0)
        roi_size = (x1 - x0, y1 - y0)
        intensity = cv2.resize(intensity, roi_size, interpolation=cv2.INTER_AREA)
        coverage = cv2.resize(coverage, roi_size, interpolation=cv2.INTER_AREA)
        # intensity is already weighted by coverage (0 outside the plate).
        plate = black_grey * coverage + (white_grey - black_grey) * intensity
        roi = image[y0:y1, x0:x1]
        roi *= (1.0 - coverage)
        roi += plate

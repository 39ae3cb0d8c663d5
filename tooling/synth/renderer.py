"""Headless rasterization of textured meshes through an OpenCV camera (moderngl, EGL).

One render gives, per pixel: the colour (Lambert + ambient lighting of a texture or a flat
colour), the instance id of the visible mesh (0 = background) and the camera-frame depth z in
metres (``inf`` = background). On this CPU-only machine the GL driver is Mesa's llvmpipe.

The projection is exact for OpenCV pixels (x right, y down, centre of the top-left pixel at
(0, 0)): a camera point ``(x, y, z)`` lands at ``u = fx x/z + cx, v = fy y/z + cy``. In GL's
window coordinates pixel centres are at ``i + 0.5`` and rows go up, so the clip coordinates are

    x_c = (2 fx / W) x + (2 (cx + 0.5) / W - 1) z
    y_c = -(2 fy / H) y + (1 - 2 (cy + 0.5) / H) z
    z_c = (f + n)/(f - n) z - 2 f n / (f - n),   w_c = z

and the read-back rows are flipped. Depth is written as a float attachment (not decoded from
the depth buffer), so it is the interpolated camera z itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.rigid import Rigid3
from service.geometry.types import FloatArray

_VERTEX = """
#version 330
uniform mat4 cam_from_world;
uniform mat4 clip_from_cam;
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_normal_cam;
out vec2 v_uv;
out float v_depth;
void main() {
    vec4 p_cam = cam_from_world * vec4(in_position, 1.0);
    v_normal_cam = mat3(cam_from_world) * in_normal;
    v_uv = in_uv;
    v_depth = p_cam.z;
    gl_Position = clip_from_cam * p_cam;
}
"""

_FRAGMENT = """
#version 330
uniform sampler2D albedo;
uniform bool textured;
uniform vec3 flat_color;
uniform vec3 light_dir_cam;   // towards the light, camera frame, unit
uniform vec3 light_color;
uniform float ambient;
uniform int instance_id;
in vec3 v_normal_cam;
in vec2 v_uv;
in float v_depth;
layout(location = 0) out vec4 out_color;
layout(location = 1) out int out_id;
layout(location = 2) out float out_depth;
void main() {
    vec3 base = textured ? texture(albedo, v_uv).rgb : flat_color;
    vec3 n = normalize(v_normal_cam);
    if (!gl_FrontFacing) n = -n;
    float diffuse = max(dot(n, light_dir_cam), 0.0);
    out_color = vec4(base * (ambient + (1.0 - ambient) * diffuse * light_color), 1.0);
    out_id = instance_id;
    out_depth = v_depth;
}
"""


@dataclass(frozen=True)
class Light:
    """Directional light: direction towards the light in the world, colour, ambient share."""

    direction: tuple[float, float, float] = (0.3, -0.4, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.35


@dataclass(frozen=True)
class Frame:
    """One render: ``rgb`` (H, W, 3) uint8, ``ids`` (H, W) int32, ``depth`` (H, W) float32."""

    rgb: np.ndarray
    ids: np.ndarray
    depth: np.ndarray


def clip_from_cam(camera: CameraIntrinsics, near: float, far: float) -> FloatArray:
    """The (4, 4) matrix of the module docstring for OpenCV camera coordinates."""
    W, H = camera.width, camera.height
    M = np.zeros((4, 4))
    M[0, 0], M[0, 2] = 2 * camera.fx / W, 2 * (camera.cx + 0.5) / W - 1
    M[1, 1], M[1, 2] = -2 * camera.fy / H, 1 - 2 * (camera.cy + 0.5) / H
    M[2, 2], M[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    M[3, 2] = 1.0
    return M


class Renderer:
    """An offscreen GL context with the meshes of one scene.

    Meshes are added once (world coordinates); each :meth:`render` call draws them all from a
    camera. Not thread-safe; one renderer per process.
    """

    def __init__(self, width: int, height: int, near: float = 0.02, far: float = 50.0) -> None:
        import moderngl  # optional dependency (the "synth" extra): imported only here

        self.width, self.height, self.near, self.far = width, height, near, far
        # Typed as Any: moderngl's stubs type uniforms as a union without ``.value``.
        create: Any = moderngl.create_standalone_context  # its stub mistypes ``backend``
        self.ctx: Any = create(backend="egl")
        self.program: Any = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self._color = self.ctx.texture((width, height), 4)
        self._ids = self.ctx.texture((width, height), 1, dtype="i4")
        self._depth_out = self.ctx.texture((width, height), 1, dtype="f4")
        self._depth = self.ctx.depth_renderbuffer((width, height))
        self.fbo: Any = self.ctx.framebuffer([self._color, self._ids, self._depth_out], self._depth)
        self._meshes: list[tuple[Any, Any, bool, tuple[float, float, float], int]] = []

    def add_mesh(self, vertices: FloatArray, faces: np.ndarray, instance_id: int, *,
                 normals: FloatArray | None = None, uv: FloatArray | None = None,
                 texture: np.ndarray | None = None,
                 color: tuple[float, float, float] = (0.7, 0.7, 0.7)) -> None:
        """Add a triangle mesh in world coordinates (m).

        Args:
            vertices: (V, 3) positions.
            faces: (F, 3) vertex indices.
            instance_id: > 0, written to the id image where the mesh is visible.
            normals: (V, 3) vertex normals (default: area-weighted face normals).
            uv: (V, 2) texture coordinates in [0, 1] (v up).
            texture: (h, w, 3) uint8 RGB image sampled with ``uv``.
            color: flat RGB in [0, 1] when there is no texture.
        """
        if instance_id <= 0:
            raise ValueError("instance_id must be > 0 (0 is the background)")
        v = np.asarray(vertices, np.float32)
        f = np.asarray(faces, np.int32)
        n = _vertex_normals(v, f) if normals is None else np.asarray(normals, np.float32)
        t = np.zeros((len(v), 2), np.float32) if uv is None else np.asarray(uv, np.float32)
        data = np.hstack([v, n, t]).astype(np.float32)
        vbo = self.ctx.buffer(data.tobytes())
        ibo = self.ctx.buffer(f.tobytes())
        vao = self.ctx.vertex_array(self.program, [(vbo, "3f 3f 2f", "in_position", "in_normal",
                                                    "in_uv")], ibo)
        tex = None
        if texture is not None and uv is not None:
            img = np.ascontiguousarray(np.asarray(texture, np.uint8)[::-1])  # GL rows go up
            tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
            tex.build_mipmaps()
        self._meshes.append((vao, tex, tex is not None, color, instance_id))

    def render(self, camera: CameraIntrinsics, cam_from_world: Rigid3,
               light: Light | None = None, background: tuple[int, int, int] = (0, 0, 0)
               ) -> Frame:
        """Draw every mesh from ``cam_from_world``; pixels follow OpenCV's convention."""
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError("camera size differs from the renderer's")
        light = light or Light()
        self.fbo.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.fbo.clear(*(c / 255 for c in background), 1.0)
        self._ids.write(np.zeros((self.height, self.width), np.int32).tobytes())
        self._depth_out.write(np.full((self.height, self.width), np.inf, np.float32).tobytes())
        prog = self.program
        prog["cam_from_world"].write(cam_from_world.matrix().T.astype("f4").tobytes())
        prog["clip_from_cam"].write(clip_from_cam(camera, self.near, self.far).T.astype("f4")
                                    .tobytes())
        d = cam_from_world.R @ np.asarray(light.direction, float)
        prog["light_dir_cam"].value = tuple(float(x) for x in d / np.linalg.norm(d))
        prog["light_color"].value = light.color
        prog["ambient"].value = light.ambient
        for vao, tex, textured, color, iid in self._meshes:
            prog["textured"].value = textured
            prog["flat_color"].value = color
            prog["instance_id"].value = iid
            if tex is not None:
                tex.use(0)
                prog["albedo"].value = 0
            vao.render()
        return self._read()

    def _read(self) -> Frame:
        H, W = self.height, self.width
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0), np.uint8)
        ids = np.frombuffer(self._ids.read(), np.int32)
        depth = np.frombuffer(self._depth_out.read(), np.float32)
        return Frame(rgb.reshape(H, W, 3)[::-1].copy(), ids.reshape(H, W)[::-1].copy(),
                     depth.reshape(H, W)[::-1].copy())

    def release(self) -> None:
        """Free the GL context."""
        self.ctx.release()


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) of a triangle mesh."""
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], face_n)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.asarray(n / np.where(norm > 0, norm, 1.0), np.float32)

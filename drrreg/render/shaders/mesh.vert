#version 330 core
// Places a mesh vertex in the camera (source or detector) frame and projects it.
// clip_from_camera maps pixel centres (u, v) exactly onto framebuffer texel centres
// (see drrreg/render/views.py: clip_from_camera), with rows v running up the framebuffer
// so that glReadPixels returns row v = 0 first.
layout(location = 0) in vec3 position_mesh;   // mm, mesh frame
uniform mat4 camera_from_mesh;
uniform mat4 clip_from_camera;
out vec3 position_camera;                     // mm, camera frame

void main() {
    vec4 p = camera_from_mesh * vec4(position_mesh, 1.0);
    position_camera = p.xyz;
    gl_Position = clip_from_camera * p;
}

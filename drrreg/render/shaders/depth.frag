#version 330 core
// Depth along the ray in mm: distance from the X-ray source (perspective) or
// from the detector frame's z = 0 plane (orthographic).  The depth test keeps
// the nearest surface.
in vec3 position_camera;
uniform bool perspective;
out float depth_mm;

void main() {
    depth_mm = perspective ? length(position_camera) : position_camera.z;
}

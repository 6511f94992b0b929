#version 330 core
// One brick of a volume (a box in texture coordinates, drawn instanced) placed
// in clip space.  Texture coordinates: voxel (i, j, k) centre at
// ((i, j, k) + 0.5) / (ni, nj, nk), so the volume's box (centres plus half a
// voxel) is [0, 1]^3.
layout(location = 0) in vec3 corner;      // 0 or 1 per axis: a corner of the unit cube
layout(location = 1) in vec3 brick_lo;    // per instance, texture coordinates
layout(location = 2) in vec3 brick_hi;
uniform mat4 clip_from_texture;
flat out vec3 lo;
flat out vec3 hi;

void main() {
    lo = brick_lo;
    hi = brick_hi;
    gl_Position = clip_from_texture * vec4(mix(brick_lo, brick_hi, corner), 1.0);
}

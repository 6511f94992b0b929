#version 330 core
// A box of a volume in clip space: one of its occupied boxes (drawn instanced),
// or with whole_box the volume's box.  Texture coordinates: voxel (i, j, k)
// centre at ((i, j, k) + 0.5) / (ni, nj, nk), so the volume's box (centres
// plus half a voxel) is [0, 1]^3.
layout(location = 0) in vec3 corner;      // 0 or 1 per axis: a corner of the unit cube
layout(location = 1) in vec3 box_lo;      // per instance, texture coordinates
layout(location = 2) in vec3 box_hi;
uniform mat4 clip_from_texture;
uniform vec4 camera_z_from_texture;       // row 3 of camera_from_texture
uniform bool whole_box;
out float camera_z;                       // the ray parameter t of the pixel's ray at this point

void main() {
    vec4 p = vec4(whole_box ? corner : mix(box_lo, box_hi, corner), 1.0);
    camera_z = dot(camera_z_from_texture, p);
    gl_Position = clip_from_texture * p;
}

#version 330 core
// X-ray path length through closed meshes, accumulated by additive blending
// (GL_ONE, GL_ONE) into a float target with depth test and culling off.
// A ray enters a closed mesh through front faces and leaves through back faces,
// so  L = sum(back-face distances) - sum(front-face distances).  Each mesh's
// contribution is weighted by its linear attenuation (1 gives millimetres).
// Entries and exits pair up, so subtracting a reference distance near the mesh
// (its bounding-sphere centre) leaves L unchanged and keeps float32 sums small.
in vec3 position_camera;
uniform bool perspective;
uniform float attenuation;
uniform float reference_mm;
out float weighted_length;

void main() {
    float d = (perspective ? length(position_camera) : position_camera.z) - reference_mm;
    weighted_length = attenuation * (gl_FrontFacing ? -d : d);
}

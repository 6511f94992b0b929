#version 330 core
// Where each pixel's ray enters and leaves a volume's occupied boxes: drawn
// with culling off and blending GL_MIN into two float targets cleared to a
// huge value, every face crossing writes t (first target) and -t (second), so
// they keep the entry and minus the exit.  For both projections the ray
// parameter t is the camera-frame z (perspective rays have direction z = 1,
// orthographic ones start on z = 0).
in float camera_z;
layout(location = 0) out float entry_t;
layout(location = 1) out float minus_exit_t;

void main() {
    entry_t = camera_z;
    minus_exit_t = -camera_z;
}

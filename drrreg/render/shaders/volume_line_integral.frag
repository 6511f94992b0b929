#version 330 core
// Line integral of attenuation (1/mm) along this fragment's pixel ray through
// a volume, between the entry and exit of its occupied boxes (volume_bounds.frag,
// read at this pixel); volumes add up by blending (GL_ONE, GL_ONE).  The
// volume's box is drawn with back faces only, so a ray is marched once.
//
// The ray of pixel (u, v) is origin + t * direction, both linear in (u, v, 1):
// texture coordinates from origin_from_pixel and direction_from_pixel, and
// camera_direction_from_pixel gives its length in mm per unit t.  Its segment
// in the volume's box is cut into the fewest equal steps of at most step_mm,
// sampled at their midpoints (exact for uniform attenuation), trilinearly,
// clamped to the edge voxels; outside the occupied boxes the attenuation is 0,
// so the samples there are skipped and nothing is lost.
uniform sampler3D attenuation_per_mm;
uniform sampler2D entry_t;
uniform sampler2D minus_exit_t;
uniform mat3 origin_from_pixel;
uniform mat3 direction_from_pixel;
uniform mat3 camera_direction_from_pixel;
uniform vec2 tile_origin;     // window position of the tile's lower-left corner
uniform float step_mm;
out float line_integral;

void main() {
    ivec2 texel = ivec2(gl_FragCoord.xy);
    float entry = texelFetch(entry_t, texel, 0).r;
    float exit = -texelFetch(minus_exit_t, texel, 0).r;
    if (!(exit > entry)) {
        discard;
    }
    vec3 pixel = vec3(gl_FragCoord.xy - tile_origin - 0.5, 1.0);
    vec3 origin = origin_from_pixel * pixel;
    vec3 direction = direction_from_pixel * pixel;
    // The steps divide the ray's whole segment in the box (slab test), as the
    // CPU reference does; only those between entry and exit are sampled.  An
    // axis the ray does not cross gets a tiny slope, not 0: its slab test then
    // gives +-huge, where 1/0 could make 0 * inf = NaN on a face.
    vec3 inverse = 1.0 / (direction + 1e-30 * vec3(equal(direction, vec3(0.0))));
    vec3 t_lo = -origin * inverse;
    vec3 t_hi = (1.0 - origin) * inverse;
    vec3 t_near = min(t_lo, t_hi);
    vec3 t_far = max(t_lo, t_hi);
    float t0 = max(max(t_near.x, t_near.y), t_near.z);
    float t1 = min(min(t_far.x, t_far.y), t_far.z);
    float length_mm = (t1 - t0) * length(camera_direction_from_pixel * pixel);
    if (!(length_mm > 0.0)) {
        discard;
    }
    int steps = int(ceil(length_mm / step_mm));
    float dt = (t1 - t0) / float(steps);
    // Samples k at t0 + (k + 0.5) dt, from the first after entry to the last before exit.
    int first = max(0, int(ceil((entry - t0) / dt - 0.5)));
    int end = min(steps, int(ceil((exit - t0) / dt - 0.5)));
    vec3 position = origin + (t0 + (float(first) + 0.5) * dt) * direction;
    vec3 advance = dt * direction;
    float sum = 0.0;
    for (int i = first; i < end; ++i) {
        sum += textureLod(attenuation_per_mm, position, 0.0).r;
        position += advance;
    }
    line_integral = sum * (length_mm / float(steps));
}

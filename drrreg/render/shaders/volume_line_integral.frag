#version 330 core
// Line integral of attenuation (1/mm) along this fragment's pixel ray through
// a volume, between the entry and exit of its occupied boxes (volume_bounds.frag,
// read at this pixel); volumes add up by blending (GL_ONE, GL_ONE).  The
// volume's box is drawn with back faces only, so a ray is marched once.
//
// The ray of pixel (u, v) is origin + t * direction, both linear in (u, v, 1):
// texture coordinates from origin_from_pixel and direction_from_pixel, and
// camera_direction_from_pixel gives its length in mm per unit t.  Its segment
// in the volume's box is cut into cells of step_mm (below), each sampled at
// its midpoint, trilinearly, clamped to the edge voxels; outside the occupied
// boxes the attenuation is 0, so the cells there are skipped and nothing is lost.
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
    // The ray's segment in the box (slab test) as the CPU reference finds it.  An
    // axis the ray does not cross gets a tiny slope, not 0: its slab test then
    // gives +-huge, where 1/0 could make 0 * inf = NaN on a face.
    vec3 inverse = 1.0 / (direction + 1e-30 * vec3(equal(direction, vec3(0.0))));
    vec3 t_lo = -origin * inverse;
    vec3 t_hi = (1.0 - origin) * inverse;
    vec3 t_near = min(t_lo, t_hi);
    vec3 t_far = max(t_lo, t_hi);
    float t0 = max(max(t_near.x, t_near.y), t_near.z);
    float t1 = min(min(t_far.x, t_far.y), t_far.z);
    float lo = max(t0, entry);
    float hi = min(t1, exit);
    if (!(hi > lo)) {
        discard;
    }
    // Cells of step_mm along the ray, centred on anchor + k dt, anchor the ray's
    // point nearest the box's centre, as the CPU reference cuts them: they move
    // with the volume, so the sum is continuous in the pose (equal steps between
    // the box's faces, their count jumping as the bone turned, made a 256 px
    // humerus DRR's gradient correlation jitter by 2e-5, 4x more).  Each cell is
    // clipped to [lo, hi] and sampled at its clipped midpoint: exact for
    // uniform attenuation.
    float mm_per_t = length(camera_direction_from_pixel * pixel);
    float dt = step_mm / mm_per_t;
    float anchor = dot(vec3(0.5) - origin, direction) / dot(direction, direction);
    int first = int(floor((lo - anchor) / dt + 0.5));
    int last = int(floor((hi - anchor) / dt + 0.5));
    float sum;
    if (first == last) {
        sum = (hi - lo) * textureLod(attenuation_per_mm, origin + 0.5 * (lo + hi) * direction, 0.0).r;
    } else {
        float first_end = anchor + (float(first) + 0.5) * dt;
        float last_start = anchor + (float(last) - 0.5) * dt;
        sum = (first_end - lo) * textureLod(attenuation_per_mm, origin + 0.5 * (lo + first_end) * direction, 0.0).r
            + (hi - last_start) * textureLod(attenuation_per_mm, origin + 0.5 * (last_start + hi) * direction, 0.0).r;
        vec3 position = origin + (anchor + float(first + 1) * dt) * direction;
        vec3 advance = dt * direction;
        float inner = 0.0;
        for (int k = first + 1; k < last; ++k) {
            inner += textureLod(attenuation_per_mm, position, 0.0).r;
            position += advance;
        }
        sum += inner * dt;
    }
    line_integral = sum * mm_per_t;
}

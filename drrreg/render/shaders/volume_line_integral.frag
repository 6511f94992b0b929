#version 330 core
// Line integral of attenuation (1/mm) through one brick of a volume, for the
// ray of this fragment's pixel; bricks and volumes add up by blending
// (GL_ONE, GL_ONE).  Only back faces are drawn, so a ray meets each brick once.
//
// The ray of pixel (u, v) is origin + t * direction, both linear in (u, v, 1):
// texture coordinates from origin_from_pixel and direction_from_pixel, and
// camera_direction_from_pixel gives its length in mm per unit t.  The segment
// inside the brick comes from the slab test; it is cut into the fewest equal
// steps of at most step_mm, sampled at their midpoints (exact for a uniform
// brick), trilinearly, clamped to the edge voxels.
flat in vec3 lo;
flat in vec3 hi;
uniform sampler3D attenuation_per_mm;
uniform mat3 origin_from_pixel;
uniform mat3 direction_from_pixel;
uniform mat3 camera_direction_from_pixel;
uniform vec2 tile_origin;     // window position of the tile's lower-left corner
uniform float step_mm;
out float line_integral;

void main() {
    vec3 pixel = vec3(gl_FragCoord.xy - tile_origin - 0.5, 1.0);
    vec3 origin = origin_from_pixel * pixel;
    vec3 direction = direction_from_pixel * pixel;
    // An axis the ray does not cross gets a tiny slope, not 0: its slab test
    // then gives +-huge, where 1/0 could make 0 * inf = NaN on a face.
    vec3 inverse = 1.0 / (direction + 1e-30 * vec3(equal(direction, vec3(0.0))));
    vec3 t_lo = (lo - origin) * inverse;
    vec3 t_hi = (hi - origin) * inverse;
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
    vec3 position = origin + (t0 + 0.5 * dt) * direction;
    vec3 advance = dt * direction;
    float sum = 0.0;
    for (int i = 0; i < steps; ++i) {
        sum += textureLod(attenuation_per_mm, position, 0.0).r;
        position += advance;
    }
    line_integral = sum * (length_mm / float(steps));
}

// prep/render/shadow.glsl: the key light's shadow map look-up, shared by every material shader
// (renderer.shader_source puts it after surface.glsl; lightloop.glsl multiplies the casting
// light's L_i by shadowVisibility, so a shader that includes the loop is shadowed with no code
// of its own).
//
// In:  u_shadow_light, the index of the light that casts (-1: none, or shadows off);
//      u_shadow_matrix, world -> shadow-map coordinates (s, t, depth) in [0, 1]^3 of the
//      orthographic light frustum the renderer fitted to the scene; u_shadow_texel_m, the world
//      size of one shadow-map texel (m, the larger of the two axes); u_shadow_map, the light's
//      depth (D24, GL_LEQUAL comparison, GL_LINEAR: each texture() call is a 2x2 hardware
//      percentage-closer filter). Nothing here depends on the camera (stereo draws both eyes
//      with the same uniforms).
// Out: visibility in [0, 1] of light i from world point P: 1 unoccluded, 0 in full shadow.
//
// Filter: 3x3 texture() taps one texel apart, each a bilinear 2x2 comparison: a 4x4-texel
// tent-weighted footprint, so a shadow edge ramps over about 3 texels instead of stair-stepping.
// Its reach is 2 texels along each axis from the look-up point (1 for the tap offsets, 1 for the
// bilinear taps), 2 sqrt(2) along a diagonal.
//
// Bias (no acne at grazing angles): the look-up point is moved off the surface along the
// shading normal by SHADOW_NORMAL_OFFSET texels times sin(theta), theta the angle between N and
// L, plus SHADOW_DEPTH_OFFSET texels towards the light. Why: every tap compares the one
// reference depth against the map a distance r <= 2 sqrt(2) texels to the side, where a plane
// tilted by theta is tan(theta) r texels deeper or shallower; a point lifted by h off the plane
// is h / cos(theta) nearer to the light than the plane under it, so h = k sin(theta) texels with
// k > 2 sqrt(2) clears the whole footprint at every theta (the margin (k - r sin(theta)) /
// cos(theta) texels grows towards grazing instead of vanishing), and near the terminator of a
// curved surface the lifted point leaves the silhouette the light sees, so it reads as lit there.
// A slope-scaled depth bias in the shadow pass (glPolygonOffset) would instead push every
// occluder away from the light by tan(theta) of its own slope, unbounded towards grazing: the
// shadows of steep walls would detach from their contact lines (peter-panning); the normal
// offset moves only the receiver's look-up, so a shadow still starts at an occluder's foot.
// The depth offset covers the depth buffer's quantisation and the light pass's rasterisation
// where theta = 0 (sin(theta) = 0, no normal offset). Cost: a shadow cast at angle theta onto
// the receiver shrinks by about SHADOW_NORMAL_OFFSET sin^2(theta) texels at its far edges
// (tests/test_render_shadow.py measures it).
//
// A look-up outside the map's s, t range is lit (the map covers the scene, so only the offset
// can leave it); a depth nearer than the map's near plane is lit (nothing is nearer).

const float SHADOW_NORMAL_OFFSET = 3.5;   // texels, times sin(theta)
const float SHADOW_DEPTH_OFFSET = 1.0;    // texels, towards the light

uniform int u_shadow_light;
uniform mat4 u_shadow_matrix;
uniform float u_shadow_texel_m;
uniform sampler2DShadow u_shadow_map;

float shadowVisibility(int i, vec3 P, vec3 N, vec3 L, float NoL) {
    if (i != u_shadow_light) return 1.0;
    float sinTheta = sqrt(max(1.0 - NoL * NoL, 0.0));
    vec3 Pb = P + u_shadow_texel_m * (SHADOW_NORMAL_OFFSET * sinTheta * N + SHADOW_DEPTH_OFFSET * L);
    vec3 c = (u_shadow_matrix * vec4(Pb, 1.0)).xyz;
    if (c.x < 0.0 || c.x > 1.0 || c.y < 0.0 || c.y > 1.0) return 1.0;
    vec2 texel = 1.0 / vec2(textureSize(u_shadow_map, 0));
    float sum = 0.0;
    for (int y = -1; y <= 1; ++y)
        for (int x = -1; x <= 1; ++x)
            sum += texture(u_shadow_map, vec3(c.xy + vec2(x, y) * texel, c.z));
    return sum / 9.0;
}

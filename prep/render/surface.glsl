// prep/render/surface.glsl: what every material's fragment shader shares: the interpolated
// inputs, the lights, the tangent frame with its fallbacks, and the outputs.
//
// In:  world-space position (m), normal, glTF TANGENT (xyz, w = handedness), TEXCOORD_0,
//      COLOR_0 from mesh.vert; the lights as uniforms, at most MAX_LIGHTS (a #define that
//      renderer.shader_source sets from prep.render.lights.MAX_LIGHTS, the one value).
// Out: o_color = linear radiance; with PREP_DEBUG_GEOMETRY also the raw interpolated
//      inputs (attachments 1..4) so that tests evaluate the reference on the same vectors.

in vec3 v_position;
in vec3 v_normal;
in vec4 v_tangent;
in vec2 v_uv;
in vec4 v_color;

#ifdef PREP_STEREO
uniform vec3 u_eyes[2];                      // the two eyes' positions, world, m
flat in int v_view;                          // which eye this fragment is of (mesh.vert)
#define u_eye u_eyes[v_view]
#else
uniform vec3 u_eye;                          // camera position, world, m
#endif
uniform int u_num_lights;                    // 0..MAX_LIGHTS
uniform vec4 u_light_vec[MAX_LIGHTS];        // w = 0: unit direction to the light; w = 1: position, m
uniform vec3 u_light_radiance[MAX_LIGHTS];   // directional: L_i; point: intensity, L_i = I / d^2
uniform bool u_double_sided;

layout(location = 0) out vec4 o_color;
#ifdef PREP_DEBUG_GEOMETRY
layout(location = 1) out vec4 o_position;    // xyz = v_position, w = 1 (coverage)
layout(location = 2) out vec4 o_normal;      // xyz = v_normal (raw), w = +1 front / -1 back face
layout(location = 3) out vec4 o_tangent;     // v_tangent (raw)
layout(location = 4) out vec4 o_uv;          // xy = v_uv
#endif

struct Surface {
    vec3 P;   // position, world, m
    vec3 N;   // unit shading normal, facing the viewer for double-sided back faces
    vec3 T;   // unit tangent, orthogonal to N
    vec3 B;   // unit bitangent = cross(N, T) * w
    vec3 V;   // unit direction to the eye
};

// The tangent frame from glTF TANGENT. Gram-Schmidt against N, since interpolation tilts T off
// the tangent plane. A zero-length tangent, or one parallel to N, gets the study's fallback
// of a fixed axis: B = N x Y, T = B x N (with X where N is parallel to Y).
void tangentFrame(vec3 N, vec4 t, out vec3 T, out vec3 B) {
    vec3 tt = t.xyz - N * dot(N, t.xyz);
    if (dot(tt, tt) < 1e-12) {
        vec3 axis = abs(N.y) < 0.999 ? vec3(0.0, 1.0, 0.0) : vec3(1.0, 0.0, 0.0);
        tt = axis - N * dot(N, axis);
    }
    T = normalize(tt);   // nonzero by construction above
    B = cross(N, T) * (t.w < 0.0 ? -1.0 : 1.0);
}

Surface surface() {
    Surface s;
    s.P = v_position;
    // A zero interpolated normal (opposite vertex normals on a crease) falls back to the
    // face normal from screen derivatives, and that (degenerate triangle) to +Z.
    vec3 face = safeNormalize(cross(dFdx(v_position), dFdy(v_position)), vec3(0.0, 0.0, 1.0));
    s.N = safeNormalize(v_normal, face);
    if (u_double_sided && !gl_FrontFacing) s.N = -s.N;
    s.V = safeNormalize(u_eye - v_position, s.N);
    tangentFrame(s.N, v_tangent, s.T, s.B);
#ifdef PREP_DEBUG_GEOMETRY
    o_position = vec4(v_position, 1.0);
    o_normal = vec4(v_normal, gl_FrontFacing ? 1.0 : -1.0);
    o_tangent = v_tangent;
    o_uv = vec4(v_uv, 0.0, 1.0);
#endif
    return s;
}

// One light as lightloop.glsl hands it to a shader: L unit direction to the light, Li its
// radiance at P, NoL = N.L > 0, and H = normalize(L + V) where hasH (false for L = -V).
struct LightSample {
    vec3 L;
    vec3 Li;
    float NoL;
    bool hasH;
    vec3 H;
};

// Direction to light i and its radiance at P. False for a point light at P itself (no
// direction: skipped rather than normalising a zero vector).
bool lightAt(int i, vec3 P, out vec3 L, out vec3 Li) {
    vec4 lv = u_light_vec[i];
    if (lv.w == 0.0) {
        L = lv.xyz;
        Li = u_light_radiance[i];
        return true;
    }
    vec3 d = lv.xyz - P;
    float d2 = dot(d, d);
    if (d2 < 1e-12) { L = vec3(0.0); Li = vec3(0.0); return false; }
    L = d * inversesqrt(d2);
    Li = u_light_radiance[i] / d2;   // inverse square law
    return true;
}

// A tangent-space normal map (glTF encoding: n = 2 rgb - 1, xy scaled by `scale`) in the
// frame (T, B, N); a texel that decodes to a zero vector leaves N as it is.
vec3 perturbNormal(Surface s, sampler2D map, vec2 uv, float scale) {
    vec3 n = texture(map, uv).rgb * 2.0 - 1.0;
    n.xy *= scale;
    return safeNormalize(s.T * n.x + s.B * n.y + s.N * n.z, s.N);
}

// prep/render/chrome.frag: polished chrome (and any smooth untextured metal, see
// prep.render.scene._library_model), a mirror of the environment with Fresnel plus the lights'
// GGX highlights:
//
//   L_o = F_schlick(f0, N.V) * envScale * env(reflect(-V, N), lod = roughness * maxLod)
//       + sum over lights with N.L > 0 of D_ggx(H) V_smith F_schlick(f0, V.H) L_i (N.L)
//
// f0 = baseColorFactor.rgb (a metal's base colour is its reflectance, glTF 2.0 Appendix B);
// roughness clamped and squared as pbr.frag (library.glsl ggxRoughness). No diffuse term (a
// metal has none) and no textures. The mirror look-up takes the mip of the roughness: a
// crude blur, as pbr.frag's (no prefiltered split-sum); a constant environment (the tests)
// is the same at every mip.
//
// In:  surface.glsl's inputs; the uniforms below. Out: o_color, linear radiance, alpha 1.

uniform vec3 u_base_color;          // f0, linear
uniform float u_roughness;          // roughnessFactor
uniform samplerCube u_env;          // linear radiance
uniform float u_env_scale;
uniform float u_env_max_lod;        // log2 of the cube face size

#include "library.glsl"

struct Pixel {
    vec3 f0;
    float a;                  // GGX alpha = roughness^2
    float NoV;                // >= MIN_NOV
};

// One light (lightloop.glsl): the GGX lobe; nothing where L = -V (no half vector).
void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l) {
    if (!l.hasH) return;
    Lo += ggxLobe(px.f0, s.N, s.V, l.H, l.Li, l.NoL, px.NoV, px.a);
}

#include "lightloop.glsl"

// The mirror term: F_schlick(f0, N.V) * scale * env(reflect(-V, N)) at mip lod (N.V clamped
// to [0, 1] inside F_schlick: a back face seen from behind reflects fully).
vec3 chromeReflection(vec3 f0, Surface s, float scale, float lod) {
    return F_schlick(f0, dot(s.N, s.V)) * scale * envRadiance(u_env, reflect(-s.V, s.N), lod);
}

void main() {
    Surface s = surface();
    float rough = ggxRoughness(u_roughness);
    Pixel px;
    px.f0 = u_base_color;
    px.a = rough * rough;
    px.NoV = max(dot(s.N, s.V), MIN_NOV);
    vec3 Lo = vec3(0.0);
    lightLoop(s, px, Lo);
    Lo += chromeReflection(px.f0, s, u_env_scale, rough * u_env_max_lod);
    o_color = vec4(Lo, 1.0);
}

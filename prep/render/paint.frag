// prep/render/paint.frag: metallic car paint (after NVIDIA's CarPaint 9, as in the study),
// per pixel, exactly as prep/schema/PREP_materials_shading.md "paint":
//
//   F   = clearcoatF0 + (1 - clearcoatF0) (1 - max(N_c.V, 0))^5
//   L_o = (1 - F) * sum over lights with N.L > 0 of (base + spec + flake)
//         + F * environmentScale * env(reflect(-V, N_c))
//
// In:  surface.glsl's inputs; the material's uniforms below. Out: o_color, linear radiance.

uniform int u_base_mode;            // 0: LUT, 1: constant u_base_color * N.L, 2: COLOR_0 * N.L
uniform sampler2D u_base_lut;       // linear RGB, s = N.L, t = N.H
uniform vec3 u_base_color;
uniform vec3 u_specular_color;
uniform float u_specular_exponent;  // [0, 256]
uniform bool u_has_flakes;
uniform sampler2D u_flake_map;      // tangent-space normals, glTF encoding
uniform float u_flake_tiling;
uniform float u_flake_scale;        // normalTextureInfo.scale
uniform vec3 u_flake_color;
uniform float u_flake_exponent;
uniform float u_flake_fade_start;   // m
uniform float u_flake_fade_end;     // m, > start
uniform float u_clearcoat_f0;
uniform bool u_has_peel;
uniform sampler2D u_peel_map;
uniform float u_peel_tiling;
uniform float u_peel_scale;
uniform samplerCube u_env;          // linear radiance
uniform float u_env_scale;

struct Pixel {
    vec3 Nf;                  // flake normal
    float fade;               // flake distance attenuation
};

// One light (lightloop.glsl): base + Blinn + flake, all indexed by H, so nothing for L = -V.
void shadeLight(inout vec3 sum, Surface s, Pixel px, LightSample l) {
    if (!l.hasH) return;                 // L = -V: no half vector
    float NoH = dot(s.N, l.H);
    vec3 base = u_base_mode == 0 ? paintBase(u_base_lut, l.NoL, NoH)
              : (u_base_mode == 1 ? u_base_color : v_color.rgb) * l.NoL;
    vec3 c = base + blinnSpecular(u_specular_color, NoH, u_specular_exponent);
    if (dot(px.Nf, l.L) > 0.0) c += flakeSpecular(u_flake_color, dot(px.Nf, l.H), u_flake_exponent, px.fade);
    sum += c * l.Li;
}

#include "lightloop.glsl"

void main() {
    Surface s = surface();
    vec3 Nc = u_has_peel ? perturbNormal(s, u_peel_map, v_uv * u_peel_tiling, u_peel_scale) : s.N;
    Pixel px;
    px.Nf = u_has_flakes ? perturbNormal(s, u_flake_map, v_uv * u_flake_tiling, u_flake_scale) : s.N;
    px.fade = flakeFade(length(u_eye - s.P), u_flake_fade_start, u_flake_fade_end);
    float F = F_schlickScalar(u_clearcoat_f0, dot(Nc, s.V));   // max(N_c.V, 0) inside

    vec3 sum = vec3(0.0);
    lightLoop(s, px, sum);
    vec3 Lo = (1.0 - F) * sum + F * clearcoatReflection(u_env, Nc, s.V, u_env_scale);
    o_color = vec4(Lo, 1.0);
}

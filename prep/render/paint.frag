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

void main() {
    Surface s = surface();
    vec3 Nc = u_has_peel ? perturbNormal(s, u_peel_map, v_uv * u_peel_tiling, u_peel_scale) : s.N;
    vec3 Nf = u_has_flakes ? perturbNormal(s, u_flake_map, v_uv * u_flake_tiling, u_flake_scale) : s.N;
    float fade = flakeFade(length(u_eye - s.P), u_flake_fade_start, u_flake_fade_end);
    float F = F_schlickScalar(u_clearcoat_f0, dot(Nc, s.V));   // max(N_c.V, 0) inside

    vec3 sum = vec3(0.0);
    for (int i = 0; i < u_num_lights; ++i) {
        vec3 L, Li;
        if (!lightAt(i, s.P, L, Li)) continue;
        float NoL = dot(s.N, L);
        if (NoL <= 0.0) continue;            // below the horizon: skipped before H is formed
        vec3 h = L + s.V;
        if (dot(h, h) < 1e-12) continue;     // L = -V: no half vector
        vec3 H = normalize(h);
        float NoH = dot(s.N, H);
        vec3 base = u_base_mode == 0 ? paintBase(u_base_lut, NoL, NoH)
                  : (u_base_mode == 1 ? u_base_color : v_color.rgb) * NoL;
        vec3 c = base + blinnSpecular(u_specular_color, NoH, u_specular_exponent);
        if (dot(Nf, L) > 0.0) c += flakeSpecular(u_flake_color, dot(Nf, H), u_flake_exponent, fade);
        sum += c * Li;
    }
    vec3 Lo = (1.0 - F) * sum + F * clearcoatReflection(u_env, Nc, s.V, u_env_scale);
    o_color = vec4(Lo, 1.0);
}

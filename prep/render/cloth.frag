// prep/render/cloth.frag: leather and fabric (PREP_materials_shading model "cloth",
// prep/schema/PREP_materials_shading.md): glTF's dielectric metallic-roughness base under a
// normal map, with KHR_materials_sheen's sheen layer over it, per pixel:
//
//   N    = the normal map's normal in (T, B, N) at TEXCOORD_0 * normalTiling (perturbNormal)
//   L_o  = sum over lights with N.L > 0 of (s (f_d + f_s) + f_sheen) L_i (N.L)
//          + s_V (base env_avg + F(N.V) env(R)) + sheenColor E(N.V) env_avg
//   s    = max(min(1 - max3(sheenColor) E(N.V), 1 - max3(sheenColor) E(N.L)), 0)
//   s_V  = max(1 - max3(sheenColor) E(N.V), 0)
//
// f_d, f_s, f_sheen, E below, each with its source. The base is a dielectric whatever the
// file's metallicFactor (prep writes 0 for cloth): f0 = 0.04.
// In:  surface.glsl's inputs; the uniforms below. Out: o_color, linear radiance.
// prep/render/reference.py's "cloth.frag" section is the numpy twin, function by function.

uniform vec3 u_base_color;          // baseColorFactor.rgb, linear
uniform float u_roughness;          // roughnessFactor
uniform bool u_has_normal_map;
uniform sampler2D u_normal_map;     // tangent-space normals, glTF encoding
uniform vec2 u_normal_tiling;       // repeats per TEXCOORD_0 unit (KHR_texture_transform scale)
uniform float u_normal_scale;       // normalTextureInfo.scale
uniform vec3 u_sheen_color;         // KHR_materials_sheen sheenColorFactor, linear; 0: no sheen
uniform float u_sheen_roughness;    // sheenRoughnessFactor
uniform sampler2D u_sheen_lut;      // E(s = N.X, t = sheenRoughness): the sheen's albedo
uniform samplerCube u_env;          // linear radiance
uniform float u_env_max_lod;        // the cube's lowest mip (1 x 1 faces)

const float CLOTH_F0 = 0.04;        // Schlick f0 of ior 1.5: ((1.5 - 1) / (1.5 + 1))^2
const float MIN_ROUGHNESS = 0.03;   // as pbr.frag: alpha -> 0 makes D_ggx a delta
const float MIN_SHEEN_ALPHA = 1e-3; // the Charlie exponent 1/a stays <= 1000

// The specular lobe's D_ggx and V_smithGGXCorrelated are library.glsl's (chrome, glass and
// lamp share them).
#include "library.glsl"

// Charlie sheen distribution (Estevez & Kulla 2017, "Production Friendly Microfacet Sheen
// BRDF", eq. 2; KHR_materials_sheen): D = (2 + 1/a) sin(theta_h)^(1/a) / (2 pi), a the sheen
// alpha. sin(theta_h)^(1/a) = (1 - (N.H)^2)^(1/(2a)), the base clamped to [MIN_POW_BASE, 1].
float D_charlie(float NoH, float a) {
    float sin2 = clamp(1.0 - NoH * NoH, MIN_POW_BASE, 1.0);
    return (2.0 + 1.0 / a) * pow(sin2, 0.5 / a) / (2.0 * PI);
}

// Sheen visibility (Neubelt & Pettineo 2013, "Crafting a Next-Gen Material Pipeline for The
// Order: 1886"): V = 1 / (4 (N.L + N.V - (N.L)(N.V))). With N.L > 0 and N.V >= MIN_NOV the
// bracket is >= N.L > 0.
float V_neubelt(float NoV, float NoL) {
    return 1.0 / (4.0 * (NoL + NoV - NoL * NoV));
}

// The sheen alpha a = sheenRoughness^2 (roughness clamped to [0, 1]), >= MIN_SHEEN_ALPHA.
float sheenAlpha(float roughness) {
    float r = clamp(roughness, 0.0, 1.0);
    return max(r * r, MIN_SHEEN_ALPHA);
}

// The sheen's directional albedo E(mu) = integral of D_charlie V_neubelt (N.L) dw_L over the
// hemisphere for a unit sheen colour (KHR_materials_sheen, "albedo scaling"): a table of
// (mu, sheenRoughness) computed by reference.sheen_albedo_table; textureLod 0, clamp to edge.
float sheenAlbedo(sampler2D lut, float NoX, float roughness) {
    return textureLod(lut, vec2(NoX, roughness), 0.0).r;
}

struct Pixel {
    vec3 base;                // baseColorFactor.rgb
    float a;                  // GGX alpha = roughness^2
    float aS;                 // Charlie alpha (sheenAlpha)
    float NoV;                // >= MIN_NOV
    float sheenMax;           // max3(sheenColor)
    float Ev;                 // E(N.V)
};

// One light (lightloop.glsl). The base layer, Lambert f_d = base / pi plus the GGX lobe
// f_s = D V F with Schlick F = 0.04 + 0.96 (1 - V.H)^5, is scaled by s, KHR_materials_sheen's
// albedo scaling min(1 - max3(sheenColor) E(N.V), 1 - max3(sheenColor) E(N.L)) (clamped to
// >= 0: the Neubelt visibility lets E exceed 1 at grazing angles for a smooth sheen), and the
// sheen layer f_sheen = sheenColor D_charlie V_neubelt is added. Where L = -V (no half vector)
// only the scaled diffuse term.
void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l) {
    float El = sheenAlbedo(u_sheen_lut, l.NoL, u_sheen_roughness);
    float scale = max(min(1.0 - px.sheenMax * px.Ev, 1.0 - px.sheenMax * El), 0.0);
    vec3 fd = px.base / PI;
    if (!l.hasH) {
        Lo += scale * fd * l.Li * l.NoL;
        return;
    }
    float NoH = max(dot(s.N, l.H), 0.0);
    float VoH = clamp(dot(s.V, l.H), MIN_VOH, 1.0);
    vec3 NxH = cross(s.N, l.H);
    float fs = D_ggx(NoH, dot(NxH, NxH), px.a) * V_smithGGXCorrelated(px.NoV, l.NoL, px.a)
             * F_schlickScalar(CLOTH_F0, VoH);
    vec3 sheen = u_sheen_color * (D_charlie(NoH, px.aS) * V_neubelt(px.NoV, l.NoL));
    Lo += (scale * (fd + fs) + sheen) * l.Li * l.NoL;
}

#include "lightloop.glsl"

void main() {
    Surface s = surface();
    // The normal map's normal replaces N for every term (and for the loop's N.L > 0 test).
    if (u_has_normal_map) s.N = perturbNormal(s, u_normal_map, v_uv * u_normal_tiling, u_normal_scale);
    float rough = clamp(u_roughness, MIN_ROUGHNESS, 1.0);
    Pixel px;
    px.base = u_base_color;
    px.a = rough * rough;
    px.aS = sheenAlpha(u_sheen_roughness);
    px.NoV = max(dot(s.N, s.V), MIN_NOV);
    px.sheenMax = max(u_sheen_color.r, max(u_sheen_color.g, u_sheen_color.b));
    px.Ev = sheenAlbedo(u_sheen_lut, px.NoV, u_sheen_roughness);

    vec3 Lo = vec3(0.0);
    lightLoop(s, px, Lo);
    // Environment, as pbr.frag's: the lowest mip along N stands for the irradiance / pi (the
    // Lambert term under radiance env_avg reflects base * env_avg), and the mip of the
    // roughness along R for the specular lobe, weighted by F(N.V); both scaled by s_V. The
    // sheen reflects its directional albedo of env_avg: sheenColor E(N.V) env_avg (exact for
    // a uniform environment, by reciprocity).
    vec3 avg = textureLod(u_env, s.N, u_env_max_lod).rgb;
    vec3 R = reflect(-s.V, s.N);
    float sV = max(1.0 - px.sheenMax * px.Ev, 0.0);
    vec3 envBase = px.base * avg + F_schlickScalar(CLOTH_F0, px.NoV) * textureLod(u_env, R, rough * u_env_max_lod).rgb;
    Lo += sV * envBase + u_sheen_color * px.Ev * avg;
    o_color = vec4(Lo, 1.0);
}

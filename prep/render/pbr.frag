// prep/render/pbr.frag: the fallback for materials without PREP_materials_shading: glTF core
// metallic-roughness (GGX, height-correlated Smith, Schlick) with KHR_materials_anisotropy and
// KHR_materials_clearcoat, lit by the lights plus a crude environment term (mip-blurred cube
// map by roughness; no prefiltered split-sum). Not one of the study's shaders, and not part
// of the reference tests: it exists so that any glTF shows sensibly.
//
// In:  surface.glsl's inputs; the uniforms below. Out: o_color, linear radiance.

uniform vec4 u_base_color;          // baseColorFactor, linear
uniform bool u_has_base_tex;
uniform sampler2D u_base_tex;       // linear (decoded from sRGB on load)
uniform float u_metallic;
uniform float u_roughness;
uniform float u_anisotropy;         // KHR_materials_anisotropy strength, [0, 1]
uniform vec2 u_aniso_dir;           // (cos, sin) of its rotation in the (T, B) plane
uniform float u_clearcoat;          // KHR_materials_clearcoat factor
uniform float u_clearcoat_roughness;
uniform samplerCube u_env;
uniform float u_env_scale;
uniform float u_env_max_lod;

// Anisotropic GGX (Burley 2012), alpha = roughness^2 per axis.
float D_ggxAniso(float NoH, float ToH, float BoH, float at, float ab) {
    float d = ToH * ToH / (at * at) + BoH * BoH / (ab * ab) + NoH * NoH;
    return 1.0 / (PI * at * ab * d * d);
}

// Height-correlated Smith visibility: library.glsl's V_smithGGXCorrelated (isotropic alpha).
#include "library.glsl"

struct Pixel {
    vec3 diffuse;             // base (1 - metallic) / pi
    vec3 f0;
    vec3 Ta;                  // anisotropy axes in the tangent plane
    vec3 Ba;
    float at;                 // alpha along Ta
    float a;                  // alpha = roughness^2 (along Ba, and for Smith)
    float NoV;                // >= MIN_NOV
};

// One light (lightloop.glsl): Lambert plus GGX, nothing where L = -V.
void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l) {
    if (!l.hasH) return;
    float NoH = max(dot(s.N, l.H), 0.0);
    float VoH = clamp(dot(s.V, l.H), MIN_VOH, 1.0);
    float D = D_ggxAniso(NoH, dot(px.Ta, l.H), dot(px.Ba, l.H), px.at, px.a);
    vec3 spec = D * V_smithGGXCorrelated(px.NoV, l.NoL, px.a) * F_schlick(px.f0, VoH);
    Lo += (px.diffuse + spec) * l.Li * l.NoL;
}

#include "lightloop.glsl"

void main() {
    Surface s = surface();
    vec4 base = u_base_color * (u_has_base_tex ? texture(u_base_tex, v_uv) : vec4(1.0));
    float rough = clamp(u_roughness, 0.03, 1.0);   // alpha -> 0 makes D a delta: undefined in float
    Pixel px;
    px.a = rough * rough;
    px.at = mix(px.a, 1.0, u_anisotropy * u_anisotropy);
    px.Ta = s.T * u_aniso_dir.x + s.B * u_aniso_dir.y;
    px.Ba = cross(s.N, px.Ta);
    px.f0 = mix(vec3(0.04), base.rgb, u_metallic);
    px.diffuse = base.rgb * (1.0 - u_metallic) / PI;
    px.NoV = max(dot(s.N, s.V), MIN_NOV);
    float Fc = u_clearcoat * F_schlickScalar(0.04, px.NoV);

    vec3 Lo = vec3(0.0);
    lightLoop(s, px, Lo);
    vec3 R = reflect(-s.V, s.N);
    vec3 envSpec = textureLod(u_env, R, rough * u_env_max_lod).rgb * F_schlick(px.f0, px.NoV);
    vec3 envDiff = textureLod(u_env, s.N, u_env_max_lod).rgb * px.diffuse * PI;
    Lo += u_env_scale * (envSpec + envDiff);
    vec3 coat = u_env_scale * textureLod(u_env, R, u_clearcoat_roughness * u_env_max_lod).rgb;
    Lo = Lo * (1.0 - Fc) + Fc * coat;
    o_color = vec4(Lo, base.a);
}

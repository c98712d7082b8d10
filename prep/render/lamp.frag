// prep/render/lamp.frag: an emissive lamp behind a clear lens (glTF emissiveFactor,
// emissiveTexture and KHR_materials_emissive_strength), opaque:
//
//   L_o = emissiveFactor * emissiveStrength * emissiveTexture(uv)
//       + F_schlick(0.04, N.V) * envScale * env(reflect(-V, N), lod 0)       (the lens)
//       + sum over lights with N.L > 0 of baseColor / pi * L_i (N.L)       (Lambert)
//
// The emission is radiance in the lights' units (glTF's emissive is unitless; prep's lights
// and environment set the scale, so strength 5 reads as five times a white surface under a
// light of radiance 1). The lens is smooth glass of ior 1.5 (f0 = 0.04, mip 0). No bloom.
//
// In:  surface.glsl's inputs; the uniforms below. Out: o_color, linear radiance, alpha 1.

uniform vec4 u_base_color;          // baseColorFactor, linear
uniform bool u_has_base_tex;
uniform sampler2D u_base_tex;       // linear (decoded from sRGB on load)
uniform vec3 u_emissive;            // emissiveFactor, linear, [0, 1]
uniform float u_emissive_strength;  // KHR_materials_emissive_strength, >= 0
uniform bool u_has_emissive_tex;
uniform sampler2D u_emissive_tex;   // linear (decoded from sRGB on load)
uniform samplerCube u_env;          // linear radiance
uniform float u_env_scale;

#include "library.glsl"

const float LAMP_LENS_F0 = 0.04;    // f0FromIor(1.5)

struct Pixel {
    vec3 diffuse;             // baseColor / pi
};

// One light (lightloop.glsl): Lambert only (no half vector needed).
void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l) {
    Lo += px.diffuse * l.Li * l.NoL;
}

#include "lightloop.glsl"

// The emitted radiance: emissiveFactor * strength * the emissive texel (glTF 2.0, 3.9.4:
// "the emissive color ... multiplied by the texture").
vec3 lampEmission(vec3 factor, float strength, vec3 texel) {
    return factor * strength * texel;
}

// The lens: F_schlick(0.04, N.V) * scale * env(reflect(-V, N)) at mip 0 (smooth).
vec3 lensReflection(Surface s, float scale) {
    return F_schlickScalar(LAMP_LENS_F0, dot(s.N, s.V)) * scale * envRadiance(u_env, reflect(-s.V, s.N), 0.0);
}

void main() {
    Surface s = surface();
    vec4 base = u_base_color * (u_has_base_tex ? texture(u_base_tex, v_uv) : vec4(1.0));
    vec3 texel = u_has_emissive_tex ? texture(u_emissive_tex, v_uv).rgb : vec3(1.0);
    Pixel px;
    px.diffuse = base.rgb / PI;
    vec3 Lo = lampEmission(u_emissive, u_emissive_strength, texel) + lensReflection(s, u_env_scale);
    lightLoop(s, px, Lo);
    o_color = vec4(Lo, 1.0);
}

// prep/render/glass.frag: glass, any material with KHR_materials_transmission > 0, drawn in the
// renderer's transparent pass (prep/render/library.py: after every opaque part, no depth
// pre-pass, depth test on and depth writes off, parts back to front) and composited onto what
// is behind by dual-source blending (GL 3.3 core, ARB_blend_func_extended):
//
//   framebuffer.rgb = o_color.rgb + o_transmit.rgb * framebuffer.rgb
//   framebuffer.a   = o_color.a   + o_transmit.a   * framebuffer.a
//
// with, per pixel (f0 = ((ior - 1) / (ior + 1))^2 from KHR_materials_ior, ior default 1.5;
// F = F_schlick(f0, N.V); t = transmissionFactor; tint = baseColor; glTF 2.0 Appendix B's
// fresnel_mix(ior, mix(diffuse, tint * btdf, t), specular) with a smooth BTDF):
//
//   reflected  R_o = F * envScale * env(reflect(-V, N), lod = roughness * maxLod)
//                  + sum over lights of D_ggx V_smith F_schlick(f0, V.H) L_i (N.L)
//                  + (1 - F)(1 - t) * base * (sum of L_i (N.L) / pi + envScale * env(N, maxLod))
//   transmittance Tr = (1 - F) * t * tint                       (per channel)
//
// Thin-walled glass (no KHR_materials_volume, or thicknessFactor 0; what glTF says of
// transmission without a volume: nothing seen through it is displaced): o_color = (R_o, A),
// o_transmit = (Tr, 1 - A), A = 1 - mean(Tr) the coverage ("opacity"): over an opaque pixel
// (alpha 1) the alpha stays 1; over the cleared background (0, 0, 0, 0) the pixel holds
// (R_o, A), which tonemap.frag reads as premultiplied: display = mix(background,
// tonemap(R_o / A), A), i.e. the background shows through by the mean transmittance (the
// tint's hue over the background is lost: the background is a display colour, not radiance).
//
// Volume glass (thicknessFactor > 0): what is seen through the body is bent. Real-time scheme,
// one refraction: the environment along the refracted ray T = refract(-V, N, 1 / ior), at the
// roughness's mip, attenuated by Beer-Lambert over the thickness (KHR_materials_volume:
// attenuationColor^(thicknessFactor / attenuationDistance)). It replaces what is behind
// (o_color = (R_o + Tr * att * envScale * env(T), 1), o_transmit = 0): a solid glass body
// shows the bent surroundings, not the parts behind it (no screen-space copy of the scene).
//
// Rough thin glass does not blur what is behind it (roughness widens the highlights and the
// reflection's mip only); transmissionTexture and thicknessTexture are not read.
//
// In:  surface.glsl's inputs; the uniforms below. Out: o_color and, unless
//      PREP_DEBUG_GEOMETRY (the renderer's geometry-only variant of this program: Mesa aliases
//      the second source with location 1, where the debug outputs start), o_transmit.

uniform vec4 u_base_color;          // baseColorFactor, linear: the tint
uniform bool u_has_base_tex;
uniform sampler2D u_base_tex;       // linear (decoded from sRGB on load)
uniform float u_roughness;          // roughnessFactor
uniform float u_ior;                // KHR_materials_ior, >= 1
uniform float u_transmission;       // KHR_materials_transmission transmissionFactor, (0, 1]
uniform float u_thickness;          // KHR_materials_volume thicknessFactor, m; 0: thin-walled
uniform vec3 u_attenuation_color;   // KHR_materials_volume attenuationColor
uniform float u_inv_attenuation_distance;  // 1 / attenuationDistance (m^-1); 0 for its default, infinity
uniform samplerCube u_env;          // linear radiance
uniform float u_env_scale;
uniform float u_env_max_lod;        // log2 of the cube face size

#ifndef PREP_DEBUG_GEOMETRY
layout(location = 0, index = 1) out vec4 o_transmit;   // the blend's second source
#endif

#include "library.glsl"

struct Pixel {
    float f0;                 // f0FromIor(ior)
    float a;                  // GGX alpha = roughness^2
    float NoV;                // >= MIN_NOV
    vec3 diffuse;             // (1 - F)(1 - t) * base / pi: the opaque dielectric part
};

// One light (lightloop.glsl): the opaque part's Lambert always, the GGX lobe where H exists.
void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l) {
    Lo += px.diffuse * l.Li * l.NoL;
    if (!l.hasH) return;
    Lo += ggxLobe(vec3(px.f0), s.N, s.V, l.H, l.Li, l.NoL, px.NoV, px.a);
}

#include "lightloop.glsl"

// What passes the surface, per channel: Tr = (1 - F) * t * tint.
vec3 glassTransmittance(float F, float t, vec3 tint) {
    return (1.0 - F) * t * tint;
}

// The coverage of thin glass: A = 1 - mean(Tr), in [0, 1].
float glassOpacity(vec3 Tr) {
    return clamp(1.0 - (Tr.r + Tr.g + Tr.b) / 3.0, 0.0, 1.0);
}

// Beer-Lambert through the volume (KHR_materials_volume): c^(d / attenuationDistance), per
// channel, as exp(ln(c) * d * invDistance): 1 for invDistance 0 (the default distance,
// infinity). c clamped to >= 1e-8: pow of a zero base is undefined.
vec3 volumeAttenuation(vec3 color, float thickness, float invDistance) {
    return pow(max(color, vec3(1e-8)), vec3(thickness * invDistance));
}

void main() {
    Surface s = surface();
    vec4 base = u_base_color * (u_has_base_tex ? texture(u_base_tex, v_uv) : vec4(1.0));
    float rough = ggxRoughness(u_roughness);
    float lod = rough * u_env_max_lod;
    float t = clamp(u_transmission, 0.0, 1.0);
    Pixel px;
    px.f0 = f0FromIor(u_ior);
    px.a = rough * rough;
    px.NoV = max(dot(s.N, s.V), MIN_NOV);
    float F = F_schlickScalar(px.f0, dot(s.N, s.V));   // N.V clamped to [0, 1] inside
    px.diffuse = (1.0 - F) * (1.0 - t) * base.rgb / PI;

    vec3 Lo = vec3(0.0);
    lightLoop(s, px, Lo);
    Lo += F * u_env_scale * envRadiance(u_env, reflect(-s.V, s.N), lod);
    Lo += px.diffuse * PI * u_env_scale * envRadiance(u_env, s.N, u_env_max_lod);
    vec3 Tr = glassTransmittance(F, t, base.rgb);
    vec4 transmit;
    if (u_thickness > 0.0) {
        vec3 att = volumeAttenuation(u_attenuation_color, u_thickness, u_inv_attenuation_distance);
        vec3 seen = u_env_scale * envRadiance(u_env, refractedDirection(s.N, s.V, u_ior), lod);
        o_color = vec4(Lo + Tr * att * seen, 1.0);
        transmit = vec4(0.0);
    } else {
        float A = glassOpacity(Tr);
        o_color = vec4(Lo, A);
        transmit = vec4(Tr, 1.0 - A);
    }
#ifndef PREP_DEBUG_GEOMETRY
    o_transmit = transmit;
#endif
}

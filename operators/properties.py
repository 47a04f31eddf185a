# SPDX-License-Identifier: GPL-3.0-or-later
"""``scene.detp``: the bake settings. Their defaults are the engine's table (detp_addon.bake.EXTENSION_DEFAULTS),
their hard limits the ranges the command line and the engine check (detp_addon.ranges.RANGES): a value in range
reaches the bake unclamped."""
import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..detp_addon.bake import EXTENSION_DEFAULTS as D
from ..detp_addon.quantities import QUANTITIES
from ..detp_addon.ranges import RANGES as R

QUANTITY_ITEMS = [
    ("LIGHTING", "Lighting", "Irradiance over pi (E/pi): what Cycles' Diffuse bake writes with Direct and Indirect"),
    ("COMBINED", "Combined", "Albedo times irradiance over pi: Cycles' Diffuse bake with Color too"),
    ("IRRADIANCE", "Irradiance", "Irradiance E in W/m^2"),
]
assert {q[0] for q in QUANTITY_ITEMS} == set(QUANTITIES), "the quantity enum and the engine disagree"


class DETPSettings(bpy.types.PropertyGroup):
    photons: IntProperty(name="Photons", default=D["photons"], min=R["photons"].lo, max=R["photons"].hi,
                         soft_min=1_000, soft_max=50_000_000,
                         description="Number of photons traced from the lights")
    max_bounces: IntProperty(name="Bounces", default=D["max_bounces"], min=R["max_bounces"].lo,
                             max=R["max_bounces"].hi, soft_max=32,
                             description="Maximum diffuse bounces of a photon (Cycles' default diffuse limit is 4)")
    radius: FloatProperty(name="Radius", default=D["radius"], min=R["radius"].lo, max=R["radius"].hi, soft_max=1.0, subtype="DISTANCE",
                          precision=4,
                          description="Disc radius; 0 = automatic: the mean edge length at each vertex (color attributes), "
                                      "or the texel footprint with a noise floor (image textures)")
    radius_scale: FloatProperty(name="Radius Scale", default=D["radius_scale"], min=R["radius_scale"].lo,
                                max=R["radius_scale"].hi, soft_max=4.0,
                                precision=2,
                                description="Automatic radius over the mesh spacing; 0 = from the photon count "
                                            "(2.5x at 50k photons, 1.3x at 1M, 1x past 2.6M: fewer photons, "
                                            "wider discs). Color attributes only")
    sampler: EnumProperty(name="Sampler", default=D["sampler"], items=[
        ("QMC", "Quasi-Random", "Photon paths from a scrambled Halton sequence: less noise for the same photons"),
        ("RANDOM", "Random", "Independent random photon paths"),
    ])
    direct: EnumProperty(name="Direct Light", default=D["direct"], items=[
        ("SHADOW_RAYS", "Shadow Rays", "Direct light of lamps (area, sun, point and spot) by shadow rays at "
                                       "each vertex or texel; photons carry the indirect light"),
        ("PHOTONS", "Photons", "All light from the photons"),
    ])
    direct_samples: IntProperty(name="Shadow Rays", default=D["direct_samples"], min=R["direct_samples"].lo,
                                max=R["direct_samples"].hi, soft_max=1024,
                                description="Shadow rays per vertex or texel and area light (or sun with an angle); "
                                            "0 = automatic: from the photon count, so the direct light's noise "
                                            "falls with the photons' (at least 16)")
    denoise: EnumProperty(name="Denoise", default=D["denoise"], items=[
        ("ON", "Filter", "A filter on the mesh (color attributes) or on the texels of each UV island (lightmaps) "
                         "that weighs neighbours by their measured noise and stops at creases, contact lines, "
                         "albedo edges and shadow boundaries; the noise it leaves is measured (docs/denoise.md)"),
        ("OIDN", "Open Image Denoise", "Lightmaps: Blender's own Open Image Denoise (the compositor's Denoise "
                                       "node) on discs of half the texel spacing, guided by the texels' albedo "
                                       "and normals, the islands dilated before and masked after (the texel "
                                       "filter where this Blender has no OIDN); color attributes: the mesh "
                                       "filter. Its noise is measured by running it again on the lightmaps plus a draw of their noise "
                                       "(docs/denoise.md)"),
        ("OFF", "Off", "The estimate as it is"),
    ])
    denoise_strength: FloatProperty(name="Denoise Strength", default=D["denoise_strength"],
                                    min=R["denoise_strength"].lo, max=R["denoise_strength"].hi,
                                    soft_min=0.25, soft_max=2.0, precision=2,
                                    description="The filter's reach (1 = twice the disc radius): higher removes "
                                                "more noise and blurs curved light more")
    materials: EnumProperty(name="Materials", default=D["materials"], items=[
        ("FULL", "Full", "Image textures read at each photon hit, vertex and texel; a material whose colour "
                         "comes from nodes the bake does not evaluate gets Cycles' own diffuse colour, baked "
                         "once per node tree"),
        ("TEXTURES", "Textures", "Image textures read at each point; other linked colours use their "
                                 "socket's own value"),
        ("FLAT", "Flat", "One colour per material (an image's mean colour): the fastest"),
    ])
    backend: EnumProperty(name="Backend", default="DEFAULT", items=[
        ("DEFAULT", "Preferences", "The default backend set in the add-on's preferences (GPU unless changed)"),
        ("GPU", "GPU", "Estimate on the GPU through an OpenGL 4.3 context (falls back to the CPU if none)"),
        ("CPU", "CPU", "Estimate on the CPU with numpy"),
    ])
    target: EnumProperty(name="Target", default=D["target"], items=[
        ("VERTEX_COLORS", "Color Attribute", "Write a FLOAT_COLOR attribute on each baked mesh"),
        ("IMAGE_TEXTURES", "Image Textures", "Bake a lightmap image per object through its UVs"),
    ])
    quantity: EnumProperty(name="Quantity", default=D["quantity"], items=QUANTITY_ITEMS)
    attribute: StringProperty(name="Attribute", default=D["attribute"],
                              description="Name of the FLOAT_COLOR attribute to write (made active)")
    quality: FloatProperty(name="Quality", default=D["quality"], min=R["quality"].lo, max=R["quality"].hi, subtype="FACTOR", precision=3,
                           description="Target relative noise (expected relative RMSE); 0 = trace the photon count. "
                                       "The bake traces batches until the noise estimate meets it")
    time_budget: FloatProperty(name="Time Budget", default=D["time_budget"], min=R["time_budget"].lo,
                               max=R["time_budget"].hi, unit="TIME_ABSOLUTE",
                               description="Trace batches for this many seconds (0 = off); with Quality, "
                                           "whichever is met first")
    write_noise: bpy.props.BoolProperty(name="Write Noise", default=D["write_noise"],
                                        description="Also write the per-element relative noise estimate into "
                                                    "the attribute '<Attribute>_noise'")
    seed: IntProperty(name="Seed", default=D["seed"], min=R["seed"].lo, max=R["seed"].hi,
                      description="Random seed: the same seed gives the same bake")
    resolution: IntProperty(name="Resolution", default=D["resolution"], min=R["resolution"].lo,
                            max=R["resolution"].hi, soft_max=8192,
                            description="Lightmap width and height in texels")
    uv_map: StringProperty(name="UV Map", default=D["uv_map"],
                           description="UV map to bake the lightmap through; empty = the active one (a mesh with "
                                       "none gets a new 'DETP_Lightmap' map from Smart UV Project)")
    texels_per_meter: FloatProperty(name="Texels per Metre", default=D["texels_per_meter"],
                                    min=R["texels_per_meter"].lo, max=R["texels_per_meter"].hi, soft_max=4096.0,
                                    description="Lightmap density: each object's resolution from its world area "
                                                "and UV area; 0 = use Resolution for every object")
    margin: IntProperty(name="Margin", default=D["margin"], min=R["margin"].lo, max=R["margin"].hi, soft_max=64, subtype="PIXEL",
                        description="Texels to extend each UV island outward (like Cycles' Extend margin)")
    output_dir: StringProperty(name="Output", default=D["output_dir"], subtype="DIR_PATH",
                               description="Folder for the OpenEXR lightmaps")
    last_bake: StringProperty(name="Last Bake", default="", options={"SKIP_SAVE"},
                              description="What the last bake did")
    last_bake_json: StringProperty(name="Last Bake (JSON)", default="", options={"SKIP_SAVE", "HIDDEN"},
                                   description="Timings and figures of the last bake, as JSON")


classes = (DETPSettings,)
_register, _unregister = bpy.utils.register_classes_factory(classes)


def register():
    _register()
    bpy.types.Scene.detp = PointerProperty(type=DETPSettings)


def unregister():
    del bpy.types.Scene.detp
    _unregister()

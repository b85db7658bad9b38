"""Write the shipped test scenes (Mitsuba XML 3.0.0 + small binary PLY) into this folder.

Run ``python scenes/make_scenes.py``. Needs only numpy. Every scene takes the XML substitutions
``spp`` (64), ``resx`` (128) and ``resy`` (128), uses a perspective sensor with a box
reconstruction filter and renders with ``<integrator type="sgreflect"/>`` (its defaults).
World units are metres-ish, +y is up; light intensities are in Mitsuba's units (W/sr for point
lights, W/(m² sr) for area lights).

Scenes:
  seminar_triangle_{diffuse,glossy,sharp}  one upright triangle on a grey Lambert plane, point
                                           light at 45° elevation; the triangle's reflection
                                           throws light onto the plane in view.
  glossy_ring                              a gold half-cylinder band on a plane: the ring caustic.
  glossy_ring_blocked                      the same with a grey post inside the band that shadows
                                           part of the band from the light and part of the
                                           caustic from the band (both visibility terms matter).
  cornell_glossy                           a Cornell box with a tilted rough-silver panel that
                                           throws a glossy light patch onto the green wall.
  rough_metal_floor                        a rough aluminium floor (GGX 0.5) seen low, a grey
                                           wall and an orange disk on it, a low sun: the floor
                                           mirrors the wall and the disk broadly and throws the
                                           sun's glancing reflection onto them (the warped
                                           lobes' anisotropy).
"""
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def write_ply(path, vertices, faces, normals=None):
    """Binary little-endian PLY: float32 positions (and normals), uint8-counted int32 faces."""
    vertices = np.asarray(vertices, np.float32).reshape(-1, 3)
    faces = np.asarray(faces, np.int32).reshape(-1, 3)
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    header += [f"property float {p}" for p in props]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    vdata = vertices if normals is None else np.hstack(
        [vertices, np.asarray(normals, np.float32).reshape(-1, 3)])
    fdata = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    fdata["n"], fdata["i"] = 3, faces
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vdata.astype("<f4").tobytes())
        f.write(fdata.tobytes())


def half_ring(radius=1.0, height=0.5, segments=128):
    """Half-cylinder band around +y, covering the back half (z <= 0), normals facing the axis."""
    phi = np.linspace(0.0, np.pi, segments + 1)
    x, z = radius * np.cos(phi), -radius * np.sin(phi)
    bottom = np.stack([x, np.zeros_like(x), z], 1)
    top = bottom + [0.0, height, 0.0]
    vertices = np.concatenate([bottom, top])
    inward = -np.stack([np.cos(phi), np.zeros_like(phi), -np.sin(phi)], 1)
    normals = np.concatenate([inward, inward])
    n = segments + 1
    i = np.arange(segments)
    # Winding chosen so that the geometric normal points inwards (towards the axis).
    faces = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + 1 + n], 1)])
    return vertices, faces, normals


HEADER = """<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="128"/>
    <default name="resy" value="128"/>

    <integrator type="sgreflect"/>

    <sensor type="perspective">
        <float name="fov" value="{fov}"/>
        <string name="fov_axis" value="smaller"/>
        <transform name="to_world">
            <lookat origin="{origin}" target="{target}" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="box"/>
        </film>
    </sensor>
"""

FLOOR = """
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="{half}"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.5, 0.5"/>
        </bsdf>
    </shape>
"""

TRIANGLE_BSDFS = {
    "diffuse": '<bsdf type="diffuse">\n            <rgb name="reflectance" value="0.8, 0.8, 0.8"/>\n        </bsdf>',
    "glossy": '<bsdf type="roughconductor">\n            <string name="material" value="Ag"/>\n'
              '            <string name="distribution" value="ggx"/>\n'
              '            <float name="alpha" value="0.2"/>\n        </bsdf>',
    "sharp": '<bsdf type="roughconductor">\n            <string name="material" value="Ag"/>\n'
             '            <string name="distribution" value="ggx"/>\n'
             '            <float name="alpha" value="0.05"/>\n        </bsdf>',
}


def seminar_triangle(kind):
    """One triangle (base 1.2, height 1, facing +z) upright at the origin, light at 45°."""
    elevation, dist = np.radians(45.0), 2.5
    light = (0.0, dist * np.sin(elevation), dist * np.cos(elevation))
    xml = HEADER.format(fov=40, origin="2.6, 2.4, 4.2", target="0, 0.3, 0.8")
    xml += FLOOR.format(half=3)
    xml += f"""
    <shape type="ply" id="triangle">
        <string name="filename" value="triangle.ply"/>
        {TRIANGLE_BSDFS[kind]}
    </shape>

    <emitter type="point">
        <point name="position" x="{light[0]:.4f}" y="{light[1]:.4f}" z="{light[2]:.4f}"/>
        <rgb name="intensity" value="20, 20, 20"/>
    </emitter>
</scene>
"""
    return xml


def glossy_ring(post=False):
    xml = HEADER.format(fov=38, origin="0, 3.4, 2.6", target="0, 0, -0.3")
    xml += FLOOR.format(half=3)
    xml += """
    <shape type="ply" id="ring">
        <string name="filename" value="half_ring.ply"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.1"/>
        </bsdf>
    </shape>

    <emitter type="point">
        <point name="position" x="0" y="1.6" z="5.0"/>
        <rgb name="intensity" value="80, 80, 80"/>
    </emitter>
"""
    if post:
        xml += """
    <shape type="cube" id="post">
        <transform name="to_world">
            <scale x="0.08" y="0.3" z="0.08"/>
            <translate x="0.2" y="0.3" z="-0.35"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.3, 0.3"/>
        </bsdf>
    </shape>
"""
    return xml + "</scene>\n"


def _rect(name, transform, bsdf_ref, extra=""):
    return f"""
    <shape type="rectangle" id="{name}">
        <transform name="to_world">
            {transform}
        </transform>
        <ref id="{bsdf_ref}"/>{extra}
    </shape>
"""


def cornell_glossy():
    """Cornell box [-1, 1]³ (camera at +z); a 0.7 x 0.5 rough-silver panel tilted 30° towards +x."""
    tilt, half_w = 15.0, 0.5
    panel_y = -1.0 + half_w * np.sin(np.radians(tilt)) + 0.01
    xml = HEADER.format(fov=39.3, origin="0, 0, 3.9", target="0, 0, 0")
    xml += """
    <bsdf type="diffuse" id="white"><rgb name="reflectance" value="0.8, 0.8, 0.8"/></bsdf>
    <bsdf type="diffuse" id="red"><rgb name="reflectance" value="0.57, 0.043, 0.044"/></bsdf>
    <bsdf type="diffuse" id="green"><rgb name="reflectance" value="0.105, 0.378, 0.076"/></bsdf>
    <bsdf type="roughconductor" id="silver">
        <string name="material" value="Ag"/>
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="0.1"/>
    </bsdf>
"""
    xml += _rect("floor", '<rotate x="1" angle="-90"/>\n            <translate y="-1"/>', "white")
    xml += _rect("ceiling", '<rotate x="1" angle="90"/>\n            <translate y="1"/>', "white")
    xml += _rect("back", '<translate z="-1"/>', "white")
    xml += _rect("red_wall", '<rotate y="1" angle="90"/>\n            <translate x="-1"/>', "red")
    xml += _rect("green_wall", '<rotate y="1" angle="-90"/>\n            <translate x="1"/>', "green")
    xml += _rect("light", '<scale x="0.35" y="0.3"/>\n            <rotate x="1" angle="90"/>\n'
                 '            <translate y="0.99"/>', "white",
                 '\n        <emitter type="area"><rgb name="radiance" value="8, 8, 8"/></emitter>')
    xml += _rect("panel", f'<scale x="{half_w}" y="0.35"/>\n            <rotate x="1" angle="-90"/>\n'
                 f'            <rotate z="1" angle="-{tilt:g}"/>\n'
                 f'            <translate x="-0.35" y="{panel_y:.4f}" z="-0.25"/>', "silver")
    xml += """
    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.25"/>
            <rotate y="1" angle="-20"/>
            <translate x="0.45" y="-0.75" z="0.35"/>
        </transform>
        <ref id="white"/>
    </shape>
</scene>
"""
    return xml


def rough_metal_floor():
    xml = HEADER.format(fov=45, origin="0, 1.2, 3", target="0, 0, 0")
    xml += """
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="3"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.5"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="wall">
        <transform name="to_world">
            <scale x="1.5" y="1"/>
            <translate y="1" z="-1.2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
        </bsdf>
    </shape>

    <shape type="disk" id="disk">
        <transform name="to_world">
            <scale value="0.3"/>
            <translate x="0.6" y="0.3" z="0.2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.4, 0.1"/>
        </bsdf>
    </shape>

    <emitter type="directional">
        <vector name="direction" x="0" y="-0.3" z="-1"/>
        <rgb name="irradiance" value="1, 1, 1"/>
    </emitter>
</scene>
"""
    return xml


def main():
    write_ply(HERE / "triangle.ply", [[-0.6, 0, 0], [0.6, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    write_ply(HERE / "half_ring.ply", *half_ring())
    scenes = {f"seminar_triangle_{k}.xml": seminar_triangle(k) for k in TRIANGLE_BSDFS}
    scenes["glossy_ring.xml"] = glossy_ring()
    scenes["glossy_ring_blocked.xml"] = glossy_ring(post=True)
    scenes["cornell_glossy.xml"] = cornell_glossy()
    scenes["rough_metal_floor.xml"] = rough_metal_floor()
    for name, xml in scenes.items():
        (HERE / name).write_text(xml)
        print("wrote", HERE / name)


if __name__ == "__main__":
    main()

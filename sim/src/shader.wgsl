// LatentDrive camera: one pass writes the shaded RGB image (location 0) and the class id of
// every pixel (location 1). The label output depends only on geometry (the vertex's class, and
// for the road its (s, d) coordinates); weather enters the RGB shading alone.

struct View {
    view_proj: mat4x4<f32>,
    eye: vec4<f32>,
    sun_dir: vec4<f32>,
    sun_color: vec4<f32>,
    ambient: vec4<f32>,
    sky: vec4<f32>,
    // rgb: fog colour, a: density (1/m)
    fog: vec4<f32>,
    // x: wetness, y: saturation, z: exposure, w: 1 if the centre line is dashed
    params: vec4<f32>,
    // xyz: where the headlights point (unit), w: their strength (0: off)
    head: vec4<f32>,
    // x: rain streaks, 0 … 1
    extra: vec4<f32>,
};

@group(0) @binding(0) var<uniform> view: View;

struct VsIn {
    @location(0) pos: vec3<f32>,
    @location(1) color: vec4<f32>,
    @location(2) tag: u32,
    @location(3) road: vec2<f32>,
};

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) color: vec3<f32>,
    @location(2) @interpolate(flat) tag: u32,
    @location(3) road: vec2<f32>,
};

@vertex
fn vs_main(v: VsIn) -> VsOut {
    var out: VsOut;
    out.clip = view.view_proj * vec4<f32>(v.pos, 1.0);
    out.world = v.pos;
    out.color = v.color.rgb;
    out.tag = v.tag;
    out.road = v.road;
    return out;
}

struct FsOut {
    @location(0) rgb: vec4<f32>,
    @location(1) label: u32,
};

// Integer hash of a grid cell: deterministic on every backend.
fn hash2(p: vec2<f32>) -> f32 {
    let c = vec2<i32>(floor(p));
    var h = u32(c.x) * 374761393u + u32(c.y) * 668265263u;
    h = (h ^ (h >> 13u)) * 1274126177u;
    return f32((h >> 16u) & 0xffffu) / 65535.0;
}

const CLASS_ROAD_LINE: u32 = 6u;

@fragment
fn fs_main(in: VsOut) -> FsOut {
    // Flat normal from screen-space derivatives (before any branch: derivatives need uniform
    // control flow), turned to face the camera.
    var n = normalize(cross(dpdx(in.world), dpdy(in.world)));
    let to_eye = view.eye.xyz - in.world;
    let dist = length(to_eye);
    let v = to_eye / max(dist, 1e-4);
    if (dot(n, v) < 0.0) {
        n = -n;
    }

    var cls = in.tag & 0xffu;
    let mat = (in.tag >> 8u) & 0xffu;
    var albedo = in.color;
    var gloss = 0.0;
    let wet = view.params.x;

    if (mat == 1u) {
        // Road: lane markings from road coordinates.
        let s = in.road.x;
        let ad = abs(in.road.y);
        let dashed = view.params.w > 0.5;
        let centre = ad < 0.08 && (!dashed || fract(s / 9.0) < 0.4);
        let edge = ad > 3.2 && ad < 3.35;
        if (centre || edge) {
            cls = CLASS_ROAD_LINE;
            albedo = select(vec3<f32>(0.88, 0.88, 0.86), vec3<f32>(0.9, 0.72, 0.18), centre);
        } else {
            albedo = albedo * (0.92 + 0.16 * hash2(in.world.xy * 6.0));
        }
        albedo = albedo * (1.0 - 0.45 * wet);
        gloss = 0.6 * wet;
    } else if (mat == 2u) {
        // Facade: a grid of windows on the walls (roofs are never seen).
        let along = dot(in.world.xy, vec2<f32>(-n.y, n.x));
        let wu = fract(along / 3.0);
        let wv = fract(in.world.z / 3.2);
        if (in.world.z > 1.0 && wu > 0.22 && wu < 0.78 && wv > 0.3 && wv < 0.8) {
            albedo = vec3<f32>(0.16, 0.2, 0.26);
            gloss = 0.5;
        }
    } else if (mat == 3u) {
        // Terrain: patches of grass and dirt.
        albedo = albedo * (0.85 + 0.3 * hash2(in.world.xy * 0.5)) * (1.0 - 0.25 * wet);
    } else if (mat == 4u) {
        // Sidewalk slabs with grout lines.
        if (fract(in.road.x / 1.5) < 0.04 || fract(in.road.y / 1.25) < 0.04) {
            albedo = albedo * 0.75;
        }
        albedo = albedo * (1.0 - 0.3 * wet);
        gloss = 0.3 * wet;
    }

    let diffuse = max(dot(n, normalize(view.sun_dir.xyz)), 0.0);
    // Headlights: a cone from the camera, fading with distance.
    let beam = smoothstep(0.78, 0.95, dot(-v, view.head.xyz));
    let lamp = view.head.w * beam * max(dot(n, v), 0.0) / (1.0 + dist * dist / 400.0);
    var color = albedo * (view.ambient.rgb + view.sun_color.rgb * diffuse
        + vec3<f32>(1.0, 0.95, 0.85) * lamp);
    // Wet and glassy surfaces reflect the sky, most at grazing angles.
    let c = 1.0 - max(dot(n, v), 0.0);
    color = mix(color, view.sky.rgb, gloss * (0.15 + 0.6 * c * c * c * c));
    color = mix(view.fog.rgb, color, exp(-view.fog.a * dist));
    let grey = dot(color, vec3<f32>(0.299, 0.587, 0.114));
    color = mix(vec3<f32>(grey), color, view.params.y) * view.params.z;
    // Rain: slanted streaks in screen space (one column in three may carry one), moving with
    // the car so that no two frames share them.
    let rain = view.extra.x;
    if (rain > 0.0) {
        let px = in.clip.xy;
        let col = floor(px.x + 0.25 * px.y);
        let shift = 37.0 * hash2(vec2<f32>(col, 7.0)) + 3.0 * (view.eye.x + view.eye.y);
        let seg = (px.y + shift) / 19.0;
        let on = hash2(vec2<f32>(col, floor(seg))) < 0.3 * rain && fract(seg) < 0.45;
        color = select(color, mix(color, vec3<f32>(0.78, 0.8, 0.84), 0.45), on);
    }

    var out: FsOut;
    out.rgb = vec4<f32>(clamp(color, vec3<f32>(0.0), vec3<f32>(1.0)), 1.0);
    out.label = cls;
    return out;
}

//! The track as triangles: few of them (triangle count per view is what costs on a software
//! rasterizer), cut into chunks along the road so that each view draws only what it can see.
//! Lane markings are not geometry: the road's fragment shader draws them from the road
//! coordinates `(s, d)` carried by its vertices, so the labels follow the same formula.

use crate::track::{KERB_HEIGHT, PropKind, ROAD_HALF_WIDTH, SIDEWALK_WIDTH, Track};
use bytemuck::{Pod, Zeroable};
use latentdrive_common::Class;
use nalgebra::{Point2, Point3, Vector2, Vector3};

/// Shading recipe of a vertex's triangle; the class is stored beside it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Material {
    /// Lambert-shaded colour.
    Plain = 0,
    /// Asphalt with lane markings computed from `(s, d)`; marks are labelled `road_line`.
    Road = 1,
    /// Building facade with windows.
    Facade = 2,
    /// Terrain with a little noise.
    Ground = 3,
    /// Sidewalk slabs.
    Sidewalk = 4,
}

/// One vertex: 28 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct Vertex {
    pub pos: [f32; 3],
    pub color: [u8; 4],
    /// Class id in bits 0–7, material in bits 8–15.
    pub meta: u32,
    /// Road coordinates `(s, d)`, used by [`Material::Road`].
    pub road: [f32; 2],
}

/// A contiguous range of indices and a sphere that bounds its triangles. The range holds the
/// chunk's major geometry (road, rails, buildings, trees) and then its minor geometry (small
/// props), which views draw only up close.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Chunk {
    pub first_index: u32,
    pub major_count: u32,
    pub minor_count: u32,
    pub center: [f32; 3],
    pub radius: f32,
}

impl Chunk {
    pub fn index_count(&self) -> u32 {
        self.major_count + self.minor_count
    }
}

/// Distance beyond which a chunk's minor geometry is not drawn, metres (a 0.5 m prop is under
/// two pixels there).
pub const MINOR_DISTANCE: f32 = 45.0;

/// Level of detail a triangle belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Lod {
    Major = 0,
    Minor = 1,
}

/// A whole track's mesh. Chunk 0 is the ground, drawn in every view (last: the nearer
/// geometry hides most of it, and early depth tests then skip its shading). Triangles face
/// outwards (counter-clockwise seen from outside), so back faces can be culled.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
    pub chunks: Vec<Chunk>,
}

/// Length of road per chunk, metres.
pub const CHUNK_LENGTH: f32 = 16.0;

struct Builder {
    vertices: Vec<Vertex>,
    /// Triangles per chunk and level of detail, as vertex indices.
    chunks: Vec<[Vec<u32>; 2]>,
    lod: Lod,
}

fn meta(class: Class, material: Material) -> u32 {
    class.id() as u32 | ((material as u32) << 8)
}

fn rgba(c: [u8; 3]) -> [u8; 4] {
    [c[0], c[1], c[2], 255]
}

impl Builder {
    fn chunk_of(&mut self, s: f32) -> usize {
        // Chunk 0 is the ground; road chunks start at 1.
        let k = 1 + (s.max(0.0) / CHUNK_LENGTH) as usize;
        if self.chunks.len() <= k {
            self.chunks.resize(k + 1, [Vec::new(), Vec::new()]);
        }
        k
    }

    /// A vertex, shared by the faces built on it (normals come from the rasterizer's screen-
    /// space derivatives, so sharing costs nothing in shading).
    fn vertex(&mut self, pos: [f32; 3], color: [u8; 4], meta: u32, road: [f32; 2]) -> u32 {
        self.vertices.push(Vertex {
            pos,
            color,
            meta,
            road,
        });
        (self.vertices.len() - 1) as u32
    }

    fn pos(&self, v: u32) -> Vector3<f32> {
        Vector3::from(self.vertices[v as usize].pos)
    }

    /// A triangle wound so that its front faces `outward`.
    fn tri(&mut self, chunk: usize, [a, b, c]: [u32; 3], outward: Vector3<f32>) {
        let n = (self.pos(b) - self.pos(a)).cross(&(self.pos(c) - self.pos(a)));
        let tris = &mut self.chunks[chunk][self.lod as usize];
        if n.dot(&outward) >= 0.0 {
            tris.extend_from_slice(&[a, b, c]);
        } else {
            tris.extend_from_slice(&[a, c, b]);
        }
    }

    /// A planar quad (corners in order around it) facing `outward`.
    fn quad(&mut self, chunk: usize, v: [u32; 4], outward: Vector3<f32>) {
        self.tri(chunk, [v[0], v[1], v[2]], outward);
        self.tri(chunk, [v[0], v[2], v[3]], outward);
    }

    /// An oriented box on the ground plane from height `z0` to `z1`: four sides and a top.
    #[allow(clippy::too_many_arguments)]
    fn cuboid(
        &mut self,
        chunk: usize,
        center: Point2<f32>,
        yaw: f32,
        length: f32,
        width: f32,
        z0: f32,
        z1: f32,
        color: [u8; 3],
        meta: u32,
    ) {
        let f = Vector2::new(yaw.cos(), yaw.sin()) * (length / 2.0);
        let n = Vector2::new(-yaw.sin(), yaw.cos()) * (width / 2.0);
        let corners = [
            center + f + n,
            center - f + n,
            center - f - n,
            center + f - n,
        ];
        let c = rgba(color);
        let mut bottom = [0u32; 4];
        let mut top = [0u32; 4];
        for (i, p) in corners.iter().enumerate() {
            bottom[i] = self.vertex([p.x, p.y, z0], c, meta, [0.0, 0.0]);
            top[i] = self.vertex([p.x, p.y, z1], c, meta, [0.0, 0.0]);
        }
        for i in 0..4 {
            let j = (i + 1) % 4;
            let mid = (corners[i] + corners[j].coords) / 2.0 - center;
            self.quad(
                chunk,
                [bottom[i], bottom[j], top[j], top[i]],
                Vector3::new(mid.x, mid.y, 0.0),
            );
        }
        // Tops above the camera (1.45 m) are never seen.
        if z1 < 3.0 {
            self.quad(chunk, top, Vector3::z());
        }
    }

    /// A tree crown: a hexagonal bipyramid.
    fn crown(
        &mut self,
        chunk: usize,
        center: Point3<f32>,
        radius: f32,
        half_height: f32,
        color: [u8; 3],
    ) {
        let m = meta(Class::Vegetation, Material::Plain);
        let c = rgba(color);
        let top = self.vertex([center.x, center.y, center.z + half_height], c, m, [0.0; 2]);
        let bottom = self.vertex(
            [center.x, center.y, center.z - half_height * 0.6],
            c,
            m,
            [0.0; 2],
        );
        let ring: Vec<u32> = (0..6)
            .map(|k| {
                let a = k as f32 * std::f32::consts::TAU / 6.0 + 0.3;
                self.vertex(
                    [
                        center.x + radius * a.cos(),
                        center.y + radius * a.sin(),
                        center.z,
                    ],
                    c,
                    m,
                    [0.0; 2],
                )
            })
            .collect();
        let c = center.coords;
        for k in 0..6 {
            let (a, b) = (ring[k], ring[(k + 1) % 6]);
            let side = (self.pos(a) + self.pos(b)) / 2.0 - c;
            self.tri(chunk, [a, b, top], side + Vector3::z() * half_height);
            self.tri(chunk, [b, a, bottom], side - Vector3::z() * half_height);
        }
    }
}

impl Mesh {
    /// Builds the mesh of `track`.
    pub fn build(track: &Track) -> Mesh {
        let mut b = Builder {
            vertices: Vec::new(),
            chunks: vec![[Vec::new(), Vec::new()]],
            lod: Lod::Major,
        };
        ground(&mut b, track);
        road(&mut b, track);
        rails(&mut b, track);
        props(&mut b, track);
        let mut mesh = Mesh {
            vertices: b.vertices,
            indices: Vec::new(),
            chunks: Vec::new(),
        };
        for [major, minor] in b.chunks {
            let first = mesh.indices.len() as u32;
            let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            let tris: Vec<u32> = major.iter().chain(&minor).copied().collect();
            for &i in &tris {
                let p = mesh.vertices[i as usize].pos;
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            let center = [0, 1, 2].map(|k| {
                if tris.is_empty() {
                    0.0
                } else {
                    (lo[k] + hi[k]) / 2.0
                }
            });
            let radius = if tris.is_empty() {
                0.0
            } else {
                let e = [0, 1, 2].map(|k| (hi[k] - lo[k]) / 2.0);
                (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt()
            };
            mesh.indices.extend_from_slice(&tris);
            mesh.chunks.push(Chunk {
                first_index: first,
                major_count: major.len() as u32,
                minor_count: minor.len() as u32,
                center,
                radius,
            });
        }
        mesh
    }

    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }
}

fn ground(b: &mut Builder, track: &Track) {
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in &track.points {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    let margin = 600.0;
    let m = meta(Class::Other, Material::Ground);
    let c = rgba([92, 98, 70]);
    let z = -0.03;
    let v = [
        b.vertex([lo[0] - margin, lo[1] - margin, z], c, m, [0.0; 2]),
        b.vertex([hi[0] + margin, lo[1] - margin, z], c, m, [0.0; 2]),
        b.vertex([hi[0] + margin, hi[1] + margin, z], c, m, [0.0; 2]),
        b.vertex([lo[0] - margin, hi[1] + margin, z], c, m, [0.0; 2]),
    ];
    b.quad(0, v, Vector3::z());
}

fn road(b: &mut Builder, track: &Track) {
    let road_meta = meta(Class::Road, Material::Road);
    let walk_meta = meta(Class::Sidewalk, Material::Sidewalk);
    let asphalt = rgba([78, 78, 82]);
    let slab = rgba([168, 164, 158]);
    let stations = track.stations();
    let edge = ROAD_HALF_WIDTH;
    let outer = ROAD_HALF_WIDTH + SIDEWALK_WIDTH;
    // Per station: the road's cross-section at d = -3.5, 0, 3.5 and, on each side, the
    // kerb's foot, the kerb's top and the sidewalk's outer edge.
    let mut rows: Vec<[u32; 9]> = Vec::with_capacity(stations.len());
    for &i in &stations {
        let p = track.points[i];
        let h = track.headings[i];
        let n = Vector2::new(-h.sin(), h.cos());
        let s = track.s[i];
        let at = |d: f32| p + n * d;
        let mut row = [0u32; 9];
        for (k, d) in [-edge, 0.0, edge].into_iter().enumerate() {
            let q = at(d);
            row[k] = b.vertex([q.x, q.y, 0.0], asphalt, road_meta, [s, d]);
        }
        for (k, (d, z)) in [
            (-edge, 0.0),
            (-edge, KERB_HEIGHT),
            (-outer, KERB_HEIGHT),
            (edge, 0.0),
            (edge, KERB_HEIGHT),
            (outer, KERB_HEIGHT),
        ]
        .into_iter()
        .enumerate()
        {
            let q = at(d);
            row[3 + k] = b.vertex([q.x, q.y, z], slab, walk_meta, [s, d]);
        }
        rows.push(row);
    }
    for w in 0..rows.len() - 1 {
        let (a, c) = (rows[w], rows[w + 1]);
        let chunk = b.chunk_of(track.s[stations[w]]);
        let up = Vector3::z();
        b.quad(chunk, [a[0], c[0], c[1], a[1]], up);
        b.quad(chunk, [a[1], c[1], c[2], a[2]], up);
        let h = track.headings[stations[w]];
        let left = Vector3::new(-h.sin(), h.cos(), 0.0);
        // Kerb faces look towards the road's centre; then the sidewalks' tops.
        b.quad(chunk, [a[3], c[3], c[4], a[4]], left);
        b.quad(chunk, [a[4], c[4], c[5], a[5]], up);
        b.quad(chunk, [a[6], c[6], c[7], a[7]], -left);
        b.quad(chunk, [a[7], c[7], c[8], a[8]], up);
    }
}

fn rails(b: &mut Builder, track: &Track) {
    let stations = track.stations();
    for rail in &track.rails {
        let m = meta(rail.class, Material::Plain);
        let c = rgba(rail.color);
        let sign = rail.side.sign();
        let base = if rail.d_inner > ROAD_HALF_WIDTH + 0.5 {
            KERB_HEIGHT
        } else {
            0.0
        };
        // Sample points: the rail's ends and the track's stations between them.
        let mut ss = vec![rail.s0];
        ss.extend(
            stations
                .iter()
                .map(|&i| track.s[i])
                .filter(|&s| s > rail.s0 + 0.5 && s < rail.s1 - 0.5),
        );
        ss.push(rail.s1);
        let solid = rail.thickness > 0.2;
        let mut prev: Option<[u32; 4]> = None;
        for &s in &ss {
            let inner = track.world(s, sign * rail.d_inner);
            let outer = track.world(s, sign * (rail.d_inner + rail.thickness));
            let v = [
                b.vertex([inner.x, inner.y, base], c, m, [0.0; 2]),
                b.vertex([inner.x, inner.y, base + rail.height], c, m, [0.0; 2]),
                b.vertex([outer.x, outer.y, base + rail.height], c, m, [0.0; 2]),
                b.vertex([outer.x, outer.y, base], c, m, [0.0; 2]),
            ];
            if let Some(p) = prev {
                let chunk = b.chunk_of(s);
                // The face towards the road (the far side is seen only from off the road).
                let (_, _, n) = track.frame_at(s);
                let inward = Vector3::new(n.x, n.y, 0.0) * -sign;
                b.quad(chunk, [p[0], v[0], v[1], p[1]], inward);
                if solid {
                    b.quad(chunk, [p[1], v[1], v[2], p[2]], Vector3::z());
                }
            }
            prev = Some(v);
        }
    }
}

// Long because it is one match arm per prop kind, each laying out that prop's geometry in a
// few builder calls; apart they would only pass the same builder and frame around.
fn props(b: &mut Builder, track: &Track) {
    for prop in &track.props {
        let chunk = b.chunk_of(prop.s);
        b.lod = match prop.kind {
            PropKind::Building | PropKind::Tree => Lod::Major,
            _ => Lod::Minor,
        };
        let (f, n) = (
            Vector2::new(prop.yaw.cos(), prop.yaw.sin()),
            Vector2::new(-prop.yaw.sin(), prop.yaw.cos()),
        );
        match prop.kind {
            PropKind::Building => b.cuboid(
                chunk,
                prop.pos,
                prop.yaw,
                prop.length,
                prop.width,
                0.0,
                prop.height,
                prop.color,
                meta(Class::Building, Material::Facade),
            ),
            PropKind::Tree => {
                let trunk = meta(Class::Vegetation, Material::Plain);
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.35,
                    0.35,
                    0.0,
                    prop.height * 0.5,
                    [85, 62, 40],
                    trunk,
                );
                b.crown(
                    chunk,
                    Point3::new(prop.pos.x, prop.pos.y, prop.height * 0.62),
                    prop.length / 2.0,
                    prop.height * 0.38,
                    prop.color,
                );
            }
            PropKind::Bush => b.cuboid(
                chunk,
                prop.pos,
                prop.yaw,
                prop.length,
                prop.width,
                0.0,
                prop.height,
                prop.color,
                meta(Class::Vegetation, Material::Plain),
            ),
            PropKind::StreetLight => {
                let m = meta(Class::Pole, Material::Plain);
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.18,
                    0.18,
                    KERB_HEIGHT,
                    prop.height,
                    prop.color,
                    m,
                );
                // Arm reaching over the road edge: the road is towards -d of the prop's side.
                let to_road = -track.project(prop.pos, None).d.signum();
                let arm = prop.pos + n * (to_road * 1.2);
                b.cuboid(
                    chunk,
                    arm,
                    prop.yaw,
                    0.15,
                    2.4,
                    prop.height - 0.15,
                    prop.height,
                    prop.color,
                    m,
                );
            }
            PropKind::Sign => {
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.08,
                    0.08,
                    KERB_HEIGHT,
                    prop.height,
                    [150, 150, 150],
                    meta(Class::Pole, Material::Plain),
                );
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.05,
                    prop.width,
                    prop.height,
                    prop.height + prop.width,
                    prop.color,
                    meta(Class::TrafficSign, Material::Plain),
                );
            }
            PropKind::Pedestrian => {
                let m = meta(Class::Pedestrian, Material::Plain);
                let h = prop.height;
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.25,
                    0.38,
                    KERB_HEIGHT,
                    KERB_HEIGHT + h * 0.47,
                    [45, 45, 55],
                    m,
                );
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.28,
                    0.45,
                    KERB_HEIGHT + h * 0.47,
                    KERB_HEIGHT + h * 0.85,
                    prop.color,
                    m,
                );
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    0.2,
                    0.2,
                    KERB_HEIGHT + h * 0.86,
                    KERB_HEIGHT + h,
                    [205, 170, 140],
                    m,
                );
            }
            PropKind::ParkedCar => {
                let m = meta(Class::Vehicle, Material::Plain);
                b.cuboid(
                    chunk,
                    prop.pos,
                    prop.yaw,
                    prop.length,
                    prop.width,
                    0.2,
                    0.95,
                    prop.color,
                    m,
                );
                let cabin = prop.pos - f * 0.2;
                let glass = prop.color.map(|c| c / 3 + 20);
                b.cuboid(
                    chunk,
                    cabin,
                    prop.yaw,
                    2.3,
                    prop.width - 0.15,
                    0.95,
                    prop.height,
                    glass,
                    m,
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use latentdrive_common::config::TrackKind;

    #[test]
    fn chunks_cover_every_index_once_and_bound_their_vertices() {
        let t = Track::generate(TrackKind::RightTurn, 3, 330.0);
        let m = Mesh::build(&t);
        let total: u32 = m.chunks.iter().map(|c| c.index_count()).sum();
        assert_eq!(total as usize, m.indices.len());
        let mut next = 0;
        for c in &m.chunks {
            assert_eq!(c.first_index, next);
            next += c.index_count();
            for &i in &m.indices[c.first_index as usize..(c.first_index + c.index_count()) as usize]
            {
                let p = m.vertices[i as usize].pos;
                let d = ((p[0] - c.center[0]).powi(2)
                    + (p[1] - c.center[1]).powi(2)
                    + (p[2] - c.center[2]).powi(2))
                .sqrt();
                assert!(d <= c.radius * 1.0001 + 1e-3);
            }
        }
        assert!(m.triangle_count() < 20_000, "{}", m.triangle_count());
    }

    #[test]
    fn road_and_ground_face_up() {
        let t = Track::generate(TrackKind::Curvy, 2, 330.0);
        let m = Mesh::build(&t);
        let mut checked = 0;
        for tri in m.indices.chunks_exact(3) {
            let v = [0, 1, 2].map(|k| m.vertices[tri[k] as usize]);
            let class = v[0].meta & 0xff;
            let flat = v.iter().all(|x| x.pos[2] == v[0].pos[2]);
            if flat && (class == Class::Road.id() as u32 || class == Class::Other.id() as u32) {
                let p = v.map(|x| Vector3::from(x.pos));
                let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
                assert!(n.z > 0.0, "{v:?}");
                checked += 1;
            }
        }
        assert!(checked > 50);
    }

    #[test]
    fn every_class_but_unlabeled_has_geometry() {
        let t = Track::generate(TrackKind::LeftTurn, 1, 330.0);
        let m = Mesh::build(&t);
        for class in Class::ALL.iter().skip(1) {
            if *class == Class::RoadLine {
                continue; // drawn by the road shader
            }
            assert!(
                m.vertices
                    .iter()
                    .any(|v| v.meta & 0xff == class.id() as u32),
                "{class:?}"
            );
        }
    }
}

//! A triangle mesh of the integrated surface: one vertex per defined pixel
//! (every `step`-th), with its normal and albedo colour, two triangles per
//! grid square whose corners are all defined. Written as binary PLY (MeshLab,
//! Blender) or OBJ.
//!
//! Coordinates: x right, y up (the image's top row has the largest y), z the
//! height toward the camera, all in the same unit (pixels or millimetres).
//! Triangles wind counter-clockwise seen from +z.

use std::io::Write;

use rayon::prelude::*;

use wedgelight_processing::maps::MapsRef;

/// Vertices and faces.
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    /// sRGB, 8-bit.
    pub colours: Vec<[u8; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Unit of the positions, for the file's comment.
    pub unit: String,
}

/// How a mesh is sampled and scaled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshOptions<'a> {
    /// Every `step`-th pixel becomes a vertex, in x and in y (0 counts as 1).
    pub step: usize,
    /// Scales x and y; z is already in the same unit.
    pub units_per_pixel: f32,
    /// The display scale of the albedo (as for albedo.png).
    pub albedo_scale: f32,
    /// Unit of the positions, for the file's comment.
    pub unit: &'a str,
}

/// Builds the mesh. `depth` is NaN where undefined, one value per pixel of
/// `maps`.
#[must_use]
pub fn from_depth(depth: &[f32], maps: MapsRef<'_>, options: &MeshOptions<'_>) -> Mesh {
    let MapsRef {
        width,
        height,
        normals,
        albedo,
    } = maps;
    let MeshOptions {
        step,
        units_per_pixel,
        albedo_scale,
        unit,
    } = *options;
    let step = step.max(1);
    let (gw, gh) = (width.div_ceil(step), height.div_ceil(step));
    let at =
        |gx: usize, gy: usize| (gy * step).min(height - 1) * width + (gx * step).min(width - 1);
    let mut index = vec![u32::MAX; gw * gh];
    let mut mesh = Mesh {
        positions: Vec::new(),
        normals: Vec::new(),
        colours: Vec::new(),
        triangles: Vec::new(),
        unit: unit.to_owned(),
    };
    let srgb = |v: f32| wedgelight_processing::maps::srgb8(v * albedo_scale);
    for gy in 0..gh {
        for gx in 0..gw {
            let p = at(gx, gy);
            let (z, n) = (depth[p], normals[p]);
            if !(z.is_finite() && n[0].is_finite()) {
                continue;
            }
            index[gy * gw + gx] = mesh.positions.len() as u32;
            let (x, y) = ((p % width) as f32, (p / width) as f32);
            mesh.positions
                .push([x * units_per_pixel, -y * units_per_pixel, z]);
            mesh.normals.push(n);
            mesh.colours.push(albedo[p].map(srgb));
        }
    }
    mesh.triangles = (0..gh.saturating_sub(1))
        .into_par_iter()
        .flat_map_iter(|gy| {
            let index = &index;
            (0..gw.saturating_sub(1)).flat_map(move |gx| {
                let a = index[gy * gw + gx];
                let b = index[gy * gw + gx + 1];
                let c = index[(gy + 1) * gw + gx];
                let d = index[(gy + 1) * gw + gx + 1];
                let mut t = Vec::with_capacity(2);
                if a != u32::MAX && b != u32::MAX && c != u32::MAX {
                    t.push([a, c, b]);
                }
                if b != u32::MAX && c != u32::MAX && d != u32::MAX {
                    t.push([b, c, d]);
                }
                t
            })
        })
        .collect();
    mesh
}

impl Mesh {
    /// Binary little-endian PLY with normals and vertex colours.
    pub fn write_ply(&self, out: &mut impl Write) -> std::io::Result<()> {
        write!(
            out,
            "ply\nformat binary_little_endian 1.0\ncomment Wedgelight surface, units: {}\nelement vertex {}\n\
property float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\n\
property uchar red\nproperty uchar green\nproperty uchar blue\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.unit,
            self.positions.len(),
            self.triangles.len()
        )?;
        let mut buf = Vec::with_capacity(self.positions.len() * 27 + self.triangles.len() * 13);
        for ((p, n), c) in self.positions.iter().zip(&self.normals).zip(&self.colours) {
            for v in p.iter().chain(n) {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            buf.extend_from_slice(c);
        }
        for t in &self.triangles {
            buf.push(3);
            for i in t {
                buf.extend_from_slice(&(*i as i32).to_le_bytes());
            }
        }
        out.write_all(&buf)
    }

    /// Wavefront OBJ with normals and (as most tools read them) vertex colours.
    pub fn write_obj(&self, out: &mut impl Write) -> std::io::Result<()> {
        let mut s = String::with_capacity(self.positions.len() * 80);
        s.push_str(&format!("# Wedgelight surface, units: {}\n", self.unit));
        for (p, c) in self.positions.iter().zip(&self.colours) {
            s.push_str(&format!(
                "v {} {} {} {:.4} {:.4} {:.4}\n",
                p[0],
                p[1],
                p[2],
                f32::from(c[0]) / 255.0,
                f32::from(c[1]) / 255.0,
                f32::from(c[2]) / 255.0
            ));
        }
        for n in &self.normals {
            s.push_str(&format!("vn {} {} {}\n", n[0], n[1], n[2]));
        }
        for t in &self.triangles {
            let (a, b, c) = (t[0] + 1, t[1] + 1, t[2] + 1);
            s.push_str(&format!("f {a}//{a} {b}//{b} {c}//{c}\n"));
        }
        out.write_all(s.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Mesh {
        // 3x2 pixels, the middle-bottom one undefined.
        let depth = [0.0, 1.0, 2.0, 3.0, f32::NAN, 5.0];
        let normals = [[0.0, 0.0, 1.0]; 6];
        let albedo = [[0.5; 3]; 6];
        from_depth(
            &depth,
            MapsRef::new(&normals, &albedo, 3, 2),
            &MeshOptions {
                step: 1,
                units_per_pixel: 2.0,
                albedo_scale: 1.0,
                unit: "mm",
            },
        )
    }

    #[test]
    fn vertices_faces_and_winding() {
        let m = grid();
        assert_eq!(m.positions.len(), 5);
        assert_eq!(m.positions[1], [2.0, 0.0, 1.0]);
        assert_eq!(
            m.positions[3],
            [0.0, -2.0, 3.0],
            "the second row is lower (y up)"
        );
        // The left square keeps the triangle without the missing corner; the right one has none left.
        assert_eq!(m.triangles.len(), 1);
        for t in &m.triangles {
            let [a, b, c] = t.map(|i| m.positions[i as usize]);
            let cross_z = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            assert!(cross_z > 0.0, "counter-clockwise from +z: {t:?}");
        }
        assert_eq!(m.colours[0], [188; 3], "0.5 linear is 188 in sRGB");
    }

    #[test]
    fn ply_and_obj_are_well_formed() {
        let m = grid();
        let mut ply = Vec::new();
        m.write_ply(&mut ply).expect("ply");
        let end = ply
            .windows(11)
            .position(|w| w == b"end_header\n")
            .expect("header")
            + 11;
        assert_eq!(ply.len() - end, 5 * 27 + 13);
        let header = String::from_utf8_lossy(&ply[..end]);
        assert!(header.contains("element vertex 5") && header.contains("element face 1"));
        let mut obj = Vec::new();
        m.write_obj(&mut obj).expect("obj");
        let text = String::from_utf8(obj).expect("utf-8");
        assert_eq!(text.lines().filter(|l| l.starts_with("v ")).count(), 5);
        assert_eq!(text.lines().filter(|l| l.starts_with("f ")).count(), 1);
    }
}

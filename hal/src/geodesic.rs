//! The default dome geometry, after the KU Leuven Portable Light Dome: LEDs
//! at the knots and edge midpoints of a geodesic hemisphere.
//!
//! The hemisphere is a 4-frequency icosahedral geodesic with equal-arc edge
//! subdivision, turned so that an edge midpoint of the icosahedron sits at
//! the zenith. Its knots and the arc midpoints of its edges give an even
//! net of points about 8° to 9° apart. Of those, the dome keeps the ones at
//! least [`RIM_ELEVATION_DEG`] above the horizon (lower LEDs light the
//! object at grazing angles where it shadows itself and the dome's rim gets
//! in the way) and leaves out the camera port around the zenith
//! ([`CAMERA_PORT_DEG`]). That leaves exactly 256 LEDs, adjacent ones 7.9°
//! to 9.3° apart; the paper gives 7.5° to 10.5°.

/// Lowest LED elevation kept, in degrees above the horizon.
pub const RIM_ELEVATION_DEG: f64 = 12.0;

/// Half-angle of the camera port around the zenith, in degrees: no LED there.
pub const CAMERA_PORT_DEG: f64 = 8.5;

/// Subdivision frequency of the knots.
const FREQUENCY: usize = 4;

type V3 = [f64; 3];

fn normalize(v: V3) -> V3 {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Angle between two unit vectors, in degrees.
#[must_use]
pub fn angle_deg(a: V3, b: V3) -> f64 {
    dot(a, b).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The icosahedron, a vertex at +z, faces wound consistently.
fn icosahedron() -> (Vec<V3>, Vec<[usize; 3]>) {
    let z = 1.0 / 5f64.sqrt();
    let r = 2.0 / 5f64.sqrt();
    let mut v = vec![[0.0, 0.0, 1.0]];
    for k in 0..5 {
        let a = (k as f64 * 72.0).to_radians();
        v.push([r * a.cos(), r * a.sin(), z]);
    }
    for k in 0..5 {
        let a = (k as f64 * 72.0 + 36.0).to_radians();
        v.push([r * a.cos(), r * a.sin(), -z]);
    }
    v.push([0.0, 0.0, -1.0]);
    let mut faces = Vec::with_capacity(20);
    for k in 0..5 {
        let (a, b) = (1 + k, 1 + (k + 1) % 5);
        let (c, d) = (6 + k, 6 + (k + 1) % 5);
        faces.extend([[0, a, b], [a, c, b], [b, c, d], [11, d, c]]);
    }
    (v, faces)
}

/// Rotates `points` so that unit vector `from` lands on +z (Rodrigues).
fn rotate_to_zenith(points: &mut [V3], from: V3) {
    let axis = [from[1], -from[0], 0.0];
    let s = (axis[0] * axis[0] + axis[1] * axis[1]).sqrt();
    if s < 1e-12 {
        return;
    }
    let k = [axis[0] / s, axis[1] / s, 0.0];
    let theta = from[2].clamp(-1.0, 1.0).acos();
    let (c, sn) = (theta.cos(), theta.sin());
    for p in points {
        let kd = dot(k, *p);
        let kx = [
            k[1] * p[2] - k[2] * p[1],
            k[2] * p[0] - k[0] * p[2],
            k[0] * p[1] - k[1] * p[0],
        ];
        *p = [
            p[0] * c + kx[0] * sn + k[0] * kd * (1.0 - c),
            p[1] * c + kx[1] * sn + k[1] * kd * (1.0 - c),
            p[2] * c + kx[2] * sn + k[2] * kd * (1.0 - c),
        ];
    }
}

/// The whole geodesic sphere: its knots and its edges (pairs of knot indices).
fn geodesic_sphere(frequency: usize) -> (Vec<V3>, Vec<(usize, usize)>) {
    let (mut ico, _) = icosahedron();
    let zenith = normalize([
        ico[0][0] + ico[1][0],
        ico[0][1] + ico[1][1],
        ico[0][2] + ico[1][2],
    ]);
    rotate_to_zenith(&mut ico, zenith);
    geodesic_sphere_from(&ico, frequency)
}

fn geodesic_sphere_from(ico: &[V3], frequency: usize) -> (Vec<V3>, Vec<(usize, usize)>) {
    let (_, faces) = icosahedron();
    let mut knots: Vec<V3> = Vec::new();
    let mut edges = Vec::new();
    let index_of = |p: V3, knots: &mut Vec<V3>| -> usize {
        if let Some(i) = knots.iter().position(|q| dot(*q, p) > 1.0 - 1e-12) {
            return i;
        }
        knots.push(p);
        knots.len() - 1
    };
    let f = frequency as f64;
    for face in &faces {
        let (a, b, c) = (ico[face[0]], ico[face[1]], ico[face[2]]);
        let edge_rad = dot(a, b).acos();
        // sin weights make the subdivision equal-arc along every edge.
        let w = |t: usize| (t as f64 * edge_rad / f).sin();
        let mut id = vec![vec![0usize; frequency + 1]; frequency + 1];
        for i in 0..=frequency {
            for j in 0..=frequency - i {
                let k = frequency - i - j;
                let (wi, wj, wk) = (w(i), w(j), w(k));
                let p = normalize([
                    a[0] * wi + b[0] * wj + c[0] * wk,
                    a[1] * wi + b[1] * wj + c[1] * wk,
                    a[2] * wi + b[2] * wj + c[2] * wk,
                ]);
                id[i][j] = index_of(p, &mut knots);
            }
        }
        for i in 0..frequency {
            for j in 0..frequency - i {
                let (p, q, r) = (id[i][j], id[i + 1][j], id[i][j + 1]);
                edges.extend([(p, q), (p, r), (q, r)]);
            }
        }
    }
    let mut unique: Vec<(usize, usize)> = edges
        .into_iter()
        .map(|(a, b)| (a.min(b), a.max(b)))
        .collect();
    unique.sort_unstable();
    unique.dedup();
    (knots, unique)
}

/// The default dome: 256 LED directions in the image frame, ordered from
/// the top ring down, counter-clockwise from +x within a ring.
#[must_use]
pub fn default_dome() -> Vec<[f64; 3]> {
    // The 2f-frequency equal-arc net holds the f-frequency knots exactly and
    // a point on (or within a fraction of a degree of) each edge's midpoint.
    let (points, _) = geodesic_sphere(2 * FREQUENCY);
    let rim_z = RIM_ELEVATION_DEG.to_radians().sin();
    let port_z = CAMERA_PORT_DEG.to_radians().cos();
    let mut kept: Vec<V3> = points
        .into_iter()
        .filter(|p| p[2] >= rim_z && p[2] < port_z)
        .collect();
    // Rings first (elevation rounded so that one ring sorts as one), then azimuth.
    let key = |p: &V3| {
        let ring = (p[2] * 1e6).round() as i64;
        let azimuth = p[1].atan2(p[0]).rem_euclid(std::f64::consts::TAU);
        (-ring, (azimuth * 1e9) as i64)
    };
    kept.sort_by_key(key);
    kept
}

/// `n` LED directions spread evenly over the same band of the hemisphere
/// as the default dome (a Fibonacci spiral); the default dome for 256. For
/// simulated domes of other sizes.
#[must_use]
pub fn hemisphere(n: usize) -> Vec<[f64; 3]> {
    if n == 256 {
        return default_dome();
    }
    let z_lo = RIM_ELEVATION_DEG.to_radians().sin();
    let z_hi = CAMERA_PORT_DEG.to_radians().cos();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            // Equal-area steps in z, from the top down.
            let z = z_hi - (z_hi - z_lo) * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let phi = golden * i as f64;
            [r * phi.cos(), r * phi.sin(), z]
        })
        .collect()
}

/// For each LED, the angle to its nearest neighbour, in degrees.
#[must_use]
pub fn nearest_neighbour_deg(directions: &[V3]) -> Vec<f64> {
    directions
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            directions
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(_, &b)| angle_deg(a, b))
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

/// Angles between adjacent LEDs, in degrees: LEDs are adjacent when each is
/// within 1.25 times the other's nearest-neighbour angle (on a triangulated
/// net this picks the net's edges, not its diagonals).
#[must_use]
pub fn adjacent_angles_deg(directions: &[V3]) -> Vec<f64> {
    let nearest = nearest_neighbour_deg(directions);
    let mut out = Vec::new();
    for i in 0..directions.len() {
        for j in i + 1..directions.len() {
            let a = angle_deg(directions[i], directions[j]);
            if a <= 1.25 * nearest[i] && a <= 1.25 * nearest[j] {
                out.push(a);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_dome_has_256_unit_leds_above_the_rim() {
        let d = default_dome();
        assert_eq!(d.len(), 256);
        for p in &d {
            assert!((dot(*p, *p) - 1.0).abs() < 1e-12);
            assert!(p[2] >= RIM_ELEVATION_DEG.to_radians().sin() - 1e-12);
            assert!(
                p[2] < CAMERA_PORT_DEG.to_radians().cos(),
                "the zenith is the camera's"
            );
        }
        // No two LEDs in one place, and the order starts at the top.
        assert!(nearest_neighbour_deg(&d).iter().all(|&a| a > 5.0));
        assert!(d[0][2] >= d[255][2]);
    }

    #[test]
    fn adjacent_led_angles_match_the_paper() {
        let d = default_dome();
        let adj = adjacent_angles_deg(&d);
        let lo = adj.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = adj.iter().copied().fold(0.0, f64::max);
        let mean = adj.iter().sum::<f64>() / adj.len() as f64;
        println!(
            "default dome: 256 LEDs, {} adjacent pairs, angles {lo:.2} to {hi:.2} deg (mean {mean:.2}); paper: 7.5 to 10.5",
            adj.len()
        );
        assert!(
            adj.len() > 600,
            "a triangulated net of 256 points has ~700 edges"
        );
        assert!(lo >= 7.5 && hi <= 10.5, "{lo} .. {hi}");
        let nn = nearest_neighbour_deg(&d);
        assert!(nn.iter().all(|&a| (7.5..=10.5).contains(&a)));
    }

    #[test]
    fn leds_are_the_knots_and_edge_midpoints() {
        let (knots, edges) = geodesic_sphere(FREQUENCY);
        let (net, _) = geodesic_sphere(2 * FREQUENCY);
        let nearest = |p: V3| {
            net.iter()
                .map(|&q| angle_deg(p, q))
                .fold(f64::INFINITY, f64::min)
        };
        assert!(knots.iter().all(|&k| nearest(k) < 1e-4));
        let worst = edges
            .iter()
            .map(|&(a, b)| {
                let m = normalize([
                    knots[a][0] + knots[b][0],
                    knots[a][1] + knots[b][1],
                    knots[a][2] + knots[b][2],
                ]);
                nearest(m)
            })
            .fold(0.0, f64::max);
        println!("edge midpoints lie within {worst:.3} deg of an LED");
        assert!(worst < 0.5, "{worst}");
        assert_eq!(knots.len() + edges.len(), net.len());
    }

    #[test]
    fn other_sizes_fill_the_same_band() {
        for n in [1, 8, 64, 100] {
            let d = hemisphere(n);
            assert_eq!(d.len(), n);
            assert!(d
                .iter()
                .all(|p| p[2] > 0.2 && (dot(*p, *p) - 1.0).abs() < 1e-12));
        }
        assert_eq!(hemisphere(256), default_dome());
    }

    #[test]
    fn dome_lights_evenly_from_all_sides() {
        // The edge-up icosahedron is symmetric under a half turn about z, so
        // the mean direction points straight up.
        let d = default_dome();
        let (sx, sy) = d.iter().fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
        assert!(sx.abs() < 1e-9 && sy.abs() < 1e-9, "{sx} {sy}");
    }
}

//! The layout of a "fatcross", the way the CDLI publishes a tablet: every
//! side in one picture, at one scale, around the obverse.
//!
//! ```text
//!            top
//!   left   obverse   right
//!           bottom
//!           reverse
//! ```
//!
//! Capture convention (what each side's image must look like for the
//! picture to read as the tablet): the obverse and the reverse as the
//! tablet is read, the reverse after turning the tablet over its bottom
//! edge, so that the reverse's top row meets the bottom edge. An edge is
//! captured with its long axis horizontal and the obverse toward the bottom
//! of the frame (top, left and right edges) or toward the top (bottom
//! edge). The top edge, the bottom edge and the reverse are placed as
//! captured; the left edge is turned 90° counter-clockwise and the right
//! edge 90° clockwise, so that both face the obverse. Each side is centred
//! on the obverse's axis (the vertical one for the top, bottom and reverse,
//! the horizontal one for the left and right edges), with a black gap
//! between sides.
//!
//! Sides keep their pixels; when they were taken at different scales, each
//! is enlarged to the finest millimetres per pixel among them, so that the
//! sides match in size as the tablet does.

/// A side of a tablet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Side {
    Obverse,
    Reverse,
    Top,
    Bottom,
    Left,
    Right,
}

impl Side {
    pub const ALL: [Side; 6] = [
        Side::Obverse,
        Side::Reverse,
        Side::Top,
        Side::Bottom,
        Side::Left,
        Side::Right,
    ];

    /// The name of the side, as `--obverse` and the kiosk spell it.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Obverse => "obverse",
            Self::Reverse => "reverse",
            Self::Top => "top",
            Self::Bottom => "bottom",
            Self::Left => "left",
            Self::Right => "right",
        }
    }

    /// The side a name means ("Obverse", "left edge", "top"), if any.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        let name = name.trim().to_ascii_lowercase();
        let name = name.strip_suffix(" edge").unwrap_or(&name);
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// How the side is turned when placed (see the module's convention).
    #[must_use]
    pub fn rotation(self) -> Rotation {
        match self {
            Self::Left => Rotation::CounterClockwise,
            Self::Right => Rotation::Clockwise,
            _ => Rotation::None,
        }
    }
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A quarter turn, or none.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rotation {
    None,
    /// 90° clockwise: the image's top row becomes its right column.
    Clockwise,
    /// 90° counter-clockwise: the image's top row becomes its left column.
    CounterClockwise,
}

impl Rotation {
    /// The size `(width, height)` of a `width` x `height` image once turned.
    #[must_use]
    pub fn turned(self, width: usize, height: usize) -> (usize, usize) {
        match self {
            Self::None => (width, height),
            _ => (height, width),
        }
    }

    /// The pixel of the unturned `width` x `height` image that lands at
    /// `(x, y)` of the turned one.
    #[must_use]
    pub fn source(self, x: usize, y: usize, width: usize, height: usize) -> (usize, usize) {
        match self {
            Self::None => (x, y),
            // Source (sx, sy) goes to (height - 1 - sy, sx).
            Self::Clockwise => (y, height - 1 - x),
            // Source (sx, sy) goes to (sy, width - 1 - sx).
            Self::CounterClockwise => (width - 1 - y, x),
        }
    }
}

/// One side as rendered: its size in pixels and, when known, its scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SideSize {
    pub side: Side,
    pub width_px: usize,
    pub height_px: usize,
    pub mm_per_pixel: Option<f64>,
}

/// Where a side goes in the canvas.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Placement {
    #[serde(serialize_with = "side_name")]
    pub side: Side,
    /// Top-left corner in the canvas.
    pub x: usize,
    pub y: usize,
    /// The side's size once rescaled, before it is turned.
    pub scaled_width: usize,
    pub scaled_height: usize,
    /// Canvas pixels per pixel of the side (1 = native).
    pub scale: f64,
    pub rotation: Rotation,
    /// The side's size in the canvas.
    pub width: usize,
    pub height: usize,
}

fn side_name<S: serde::Serializer>(side: &Side, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(side.name())
}

/// A rectangle of the canvas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Rect {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

/// The whole picture.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Layout {
    pub width: usize,
    pub height: usize,
    pub placements: Vec<Placement>,
    /// Millimetres per canvas pixel; `None` when some side's scale is
    /// unknown, and then every side is at its native pixels.
    pub mm_per_pixel: Option<f64>,
    /// The sides whose scale is unknown.
    #[serde(serialize_with = "side_names")]
    pub unknown_scale: Vec<Side>,
    /// The black between sides and around the picture.
    pub gap_px: usize,
    /// The strip below the sides for the museum number and the scale bar
    /// ([`Layout::with_footer`]); empty until then.
    pub footer: Rect,
}

fn side_names<S: serde::Serializer>(sides: &[Side], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeSeq;
    let mut seq = s.serialize_seq(Some(sides.len()))?;
    for side in sides {
        seq.serialize_element(side.name())?;
    }
    seq.end()
}

/// Why no layout can be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FatcrossError {
    #[error("there is no obverse; a fatcross is laid out around it")]
    NoObverse,
    #[error("the {0} is given twice")]
    Duplicate(Side),
    #[error("the {side} is {width}x{height} pixels; a side cannot be empty")]
    Empty {
        side: Side,
        width: usize,
        height: usize,
    },
    #[error("the {side}'s scale, {mm} mm per pixel, is not a positive number")]
    BadScale { side: Side, mm: f64 },
    #[error("the fatcross would be {width}x{height} pixels, more than an image can hold")]
    TooLarge { width: usize, height: usize },
}

/// Largest side of the canvas: PNG and TIFF both allow it, and its RGB
/// buffer stays addressable.
pub const MAX_SIDE_PX: usize = 1 << 20;

/// The gap between sides for an obverse of this size: 2% of its longer
/// side, at least 4 pixels.
#[must_use]
pub fn default_gap_px(obverse_width: usize, obverse_height: usize) -> usize {
    (obverse_width.max(obverse_height) / 50).max(4)
}

/// Lays the sides out around the obverse, with `gap_px` of black between
/// sides and around them. `mm_per_pixel`, when given, is every side's scale
/// and overrides theirs.
pub fn layout(
    sides: &[SideSize],
    gap_px: usize,
    mm_per_pixel: Option<f64>,
) -> Result<Layout, FatcrossError> {
    let mut seen: Vec<Side> = Vec::new();
    for s in sides {
        if seen.contains(&s.side) {
            return Err(FatcrossError::Duplicate(s.side));
        }
        seen.push(s.side);
        if s.width_px == 0 || s.height_px == 0 {
            return Err(FatcrossError::Empty {
                side: s.side,
                width: s.width_px,
                height: s.height_px,
            });
        }
        if let Some(mm) = mm_per_pixel.or(s.mm_per_pixel) {
            if !(mm > 0.0 && mm.is_finite()) {
                return Err(FatcrossError::BadScale { side: s.side, mm });
            }
        }
    }
    if !seen.contains(&Side::Obverse) {
        return Err(FatcrossError::NoObverse);
    }
    let unknown_scale: Vec<Side> = if mm_per_pixel.is_some() {
        Vec::new()
    } else {
        sides
            .iter()
            .filter(|s| s.mm_per_pixel.is_none())
            .map(|s| s.side)
            .collect()
    };
    // The finest scale, which every side is enlarged to.
    let target = if unknown_scale.is_empty() {
        mm_per_pixel.or_else(|| {
            sides
                .iter()
                .filter_map(|s| s.mm_per_pixel)
                .min_by(f64::total_cmp)
        })
    } else {
        None
    };
    let sized: Vec<(Side, usize, usize, f64)> = sides
        .iter()
        .map(|s| {
            let scale = match (target, mm_per_pixel.or(s.mm_per_pixel)) {
                (Some(t), Some(mm)) if (mm / t - 1.0).abs() > 1e-9 => mm / t,
                _ => 1.0,
            };
            let grow = |v: usize| ((v as f64 * scale).round() as usize).max(1);
            (s.side, grow(s.width_px), grow(s.height_px), scale)
        })
        .collect();
    let find = |side: Side| sized.iter().find(|s| s.0 == side).copied();
    // Positions relative to the obverse's top-left corner, then shifted.
    let mut rel: Vec<(Side, i64, i64, usize, usize, f64)> = Vec::new();
    let gap = gap_px as i64;
    let Some((_, ow, oh, oscale)) = find(Side::Obverse) else {
        return Err(FatcrossError::NoObverse);
    };
    let (ow_i, oh_i) = (ow as i64, oh as i64);
    rel.push((Side::Obverse, 0, 0, ow, oh, oscale));
    // Centred on the obverse's vertical axis, going down from its bottom.
    let centred_x = |w: usize| (ow_i - w as i64).div_euclid(2);
    let centred_y = |h: usize| (oh_i - h as i64).div_euclid(2);
    if let Some((side, w, h, scale)) = find(Side::Top) {
        rel.push((side, centred_x(w), -gap - h as i64, w, h, scale));
    }
    let mut below = oh_i + gap;
    for side in [Side::Bottom, Side::Reverse] {
        if let Some((side, w, h, scale)) = find(side) {
            rel.push((side, centred_x(w), below, w, h, scale));
            below += h as i64 + gap;
        }
    }
    if let Some((side, w, h, scale)) = find(Side::Left) {
        let (tw, th) = Side::Left.rotation().turned(w, h);
        rel.push((side, -gap - tw as i64, centred_y(th), w, h, scale));
    }
    if let Some((side, w, h, scale)) = find(Side::Right) {
        let (_, th) = Side::Right.rotation().turned(w, h);
        rel.push((side, ow_i + gap, centred_y(th), w, h, scale));
    }
    let turned = |side: Side, w: usize, h: usize| side.rotation().turned(w, h);
    let min_x = rel.iter().map(|r| r.1).min().unwrap_or(0);
    let min_y = rel.iter().map(|r| r.2).min().unwrap_or(0);
    let max_x = rel
        .iter()
        .map(|r| r.1 + turned(r.0, r.3, r.4).0 as i64)
        .max()
        .unwrap_or(0);
    let max_y = rel
        .iter()
        .map(|r| r.2 + turned(r.0, r.3, r.4).1 as i64)
        .max()
        .unwrap_or(0);
    let width = (max_x - min_x + 2 * gap) as usize;
    let height = (max_y - min_y + 2 * gap) as usize;
    if width > MAX_SIDE_PX || height > MAX_SIDE_PX {
        return Err(FatcrossError::TooLarge { width, height });
    }
    let placements = rel
        .into_iter()
        .map(|(side, x, y, w, h, scale)| {
            let (tw, th) = turned(side, w, h);
            Placement {
                side,
                x: (x - min_x + gap) as usize,
                y: (y - min_y + gap) as usize,
                scaled_width: w,
                scaled_height: h,
                scale,
                rotation: side.rotation(),
                width: tw,
                height: th,
            }
        })
        .collect();
    Ok(Layout {
        width,
        height,
        placements,
        mm_per_pixel: target,
        unknown_scale,
        gap_px,
        footer: Rect {
            x: gap_px,
            y: height,
            width: 0,
            height: 0,
        },
    })
}

impl Layout {
    /// The layout with a strip of at least `width` x `height` below the
    /// sides (for the museum number and the scale bar), the canvas widened
    /// where the strip needs it, the sides staying centred.
    #[must_use]
    pub fn with_footer(mut self, width: usize, height: usize) -> Self {
        if width == 0 || height == 0 {
            return self;
        }
        let needed = width + 2 * self.gap_px;
        if needed > self.width {
            let shift = (needed - self.width) / 2;
            for p in &mut self.placements {
                p.x += shift;
            }
            self.width = needed;
        }
        self.footer = Rect {
            x: self.gap_px,
            y: self.height,
            width: self.width - 2 * self.gap_px,
            height,
        };
        self.height += height + self.gap_px;
        self
    }

    /// Where `side` goes, if it is in the picture.
    #[must_use]
    pub fn placement(&self, side: Side) -> Option<&Placement> {
        self.placements.iter().find(|p| p.side == side)
    }
}

/// The longest round length (1, 2 or 5 times a power of ten millimetres)
/// whose bar is at most `max_px` long at `mm_per_pixel`, with its length in
/// pixels; `None` when not even 0.001 mm fits.
#[must_use]
pub fn scale_bar(mm_per_pixel: f64, max_px: usize) -> Option<(f64, usize)> {
    if !(mm_per_pixel > 0.0 && mm_per_pixel.is_finite()) || max_px == 0 {
        return None;
    }
    let max_mm = max_px as f64 * mm_per_pixel;
    let mut best = None;
    for exp in -3..=4 {
        for m in [1.0, 2.0, 5.0] {
            let mm = m * 10f64.powi(exp);
            if mm <= max_mm * (1.0 + 1e-9) {
                best = Some(mm);
            }
        }
    }
    best.map(|mm| (mm, ((mm / mm_per_pixel).round() as usize).clamp(1, max_px)))
}

/// How a scale bar's length reads: `5 mm`, `1 cm`, `0.2 mm`.
#[must_use]
pub fn scale_label(mm: f64) -> String {
    let cm = mm / 10.0;
    if mm >= 10.0 && (cm - cm.round()).abs() < 1e-9 {
        format!("{} cm", cm.round())
    } else {
        // Round lengths print exactly at four decimals at most.
        let text = format!("{mm:.3}");
        let text = text.trim_end_matches('0').trim_end_matches('.');
        format!("{text} mm")
    }
}

/// Copies a side's (already rescaled) 8-bit RGB image into the canvas at
/// its placement, turned as the placement says. `src` is
/// `scaled_width` x `scaled_height`; pixels outside the canvas are dropped.
pub fn paste_rgb8(canvas: &mut [u8], canvas_width: usize, src: &[u8], placement: &Placement) {
    let (sw, sh) = (placement.scaled_width, placement.scaled_height);
    if src.len() < sw * sh * 3 || canvas_width == 0 {
        return;
    }
    let canvas_height = canvas.len() / 3 / canvas_width;
    for dy in 0..placement.height {
        let y = placement.y + dy;
        if y >= canvas_height {
            break;
        }
        let row = &mut canvas[y * canvas_width * 3..(y + 1) * canvas_width * 3];
        let cols = placement
            .width
            .min(canvas_width.saturating_sub(placement.x));
        if placement.rotation == Rotation::None {
            let from = &src[dy * sw * 3..dy * sw * 3 + cols * 3];
            row[placement.x * 3..(placement.x + cols) * 3].copy_from_slice(from);
            continue;
        }
        for dx in 0..cols {
            let (sx, sy) = placement.rotation.source(dx, dy, sw, sh);
            let s = (sy * sw + sx) * 3;
            let d = (placement.x + dx) * 3;
            row[d..d + 3].copy_from_slice(&src[s..s + 3]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn size(side: Side, w: usize, h: usize, mm: Option<f64>) -> SideSize {
        SideSize {
            side,
            width_px: w,
            height_px: h,
            mm_per_pixel: mm,
        }
    }

    fn all_six(mm: [Option<f64>; 6]) -> Vec<SideSize> {
        vec![
            size(Side::Obverse, 100, 80, mm[0]),
            size(Side::Reverse, 90, 70, mm[1]),
            size(Side::Top, 96, 20, mm[2]),
            size(Side::Bottom, 94, 18, mm[3]),
            size(Side::Left, 76, 16, mm[4]),
            size(Side::Right, 78, 14, mm[5]),
        ]
    }

    #[test]
    fn the_sides_sit_around_the_obverse_centred_on_its_axes_with_gaps() {
        let l = layout(&all_six([Some(0.1); 6]), 5, None).expect("layout");
        let p = |s| *l.placement(s).expect("placed");
        let (o, t, b, r) = (
            p(Side::Obverse),
            p(Side::Top),
            p(Side::Bottom),
            p(Side::Reverse),
        );
        let (le, ri) = (p(Side::Left), p(Side::Right));
        // Left edge (16 px tall, turned: 16 wide) then the gap, then the obverse.
        assert_eq!((le.width, le.height), (16, 76));
        assert_eq!((ri.width, ri.height), (14, 78));
        assert_eq!((le.x, o.x, ri.x), (5, 5 + 16 + 5, 5 + 16 + 5 + 100 + 5));
        // Top above, bottom below, reverse below the bottom, gaps of 5.
        assert_eq!((t.y, o.y), (5, 5 + 20 + 5));
        assert_eq!(b.y, o.y + 80 + 5);
        assert_eq!(r.y, b.y + 18 + 5);
        // Centred on the obverse's vertical axis...
        assert_eq!(t.x, o.x + 2);
        assert_eq!(b.x, o.x + 3);
        assert_eq!(r.x, o.x + 5);
        // ...and the edges on its horizontal one (rounded down).
        assert_eq!(le.y + 38, o.y + 40);
        assert_eq!(ri.y + 39, o.y + 40);
        assert_eq!(l.width, 5 + 16 + 5 + 100 + 5 + 14 + 5);
        assert_eq!(l.height, r.y + 70 + 5);
        assert_eq!(l.mm_per_pixel, Some(0.1));
        assert!(l.unknown_scale.is_empty());
        assert_eq!(
            [le.rotation, ri.rotation, t.rotation, r.rotation],
            [
                Rotation::CounterClockwise,
                Rotation::Clockwise,
                Rotation::None,
                Rotation::None
            ]
        );
        // No two sides overlap.
        for a in &l.placements {
            for c in &l.placements {
                if a.side != c.side {
                    let apart = a.x + a.width <= c.x
                        || c.x + c.width <= a.x
                        || a.y + a.height <= c.y
                        || c.y + c.height <= a.y;
                    assert!(apart, "{a:?} overlaps {c:?}");
                }
            }
        }
    }

    #[test]
    fn an_edge_wider_than_the_obverse_widens_the_canvas_around_it() {
        let sides = [
            size(Side::Obverse, 40, 30, None),
            size(Side::Top, 60, 10, None),
        ];
        let l = layout(&sides, 4, None).expect("layout");
        let (o, t) = (l.placements[0], l.placements[1]);
        assert_eq!((t.x, o.x), (4, 14));
        assert_eq!(l.width, 4 + 60 + 4);
    }

    #[test]
    fn differing_scales_are_enlarged_to_the_finest() {
        let mut sides = all_six([Some(0.05); 6]);
        sides[2].mm_per_pixel = Some(0.1); // the top edge, twice as coarse
        sides[4].mm_per_pixel = Some(0.075);
        let l = layout(&sides, 4, None).expect("layout");
        assert_eq!(l.mm_per_pixel, Some(0.05));
        let t = l.placement(Side::Top).expect("top");
        assert_eq!((t.scale, t.scaled_width, t.scaled_height), (2.0, 192, 40));
        let le = l.placement(Side::Left).expect("left");
        assert_eq!((le.scaled_width, le.scaled_height), (114, 24));
        assert_eq!((le.width, le.height), (24, 114));
        let o = l.placement(Side::Obverse).expect("obverse");
        assert_eq!((o.scale, o.width, o.height), (1.0, 100, 80));
        // --mm-per-pixel states one scale for all: native pixels.
        let l = layout(&sides, 4, Some(0.2)).expect("layout");
        assert!(l.placements.iter().all(|p| p.scale == 1.0));
        assert_eq!(l.mm_per_pixel, Some(0.2));
    }

    #[test]
    fn an_unknown_scale_keeps_native_pixels_and_is_named() {
        let mut sides = all_six([Some(0.05); 6]);
        sides[2].mm_per_pixel = Some(0.1);
        sides[5].mm_per_pixel = None;
        let l = layout(&sides, 4, None).expect("layout");
        assert_eq!(l.mm_per_pixel, None);
        assert_eq!(l.unknown_scale, vec![Side::Right]);
        assert!(l.placements.iter().all(|p| p.scale == 1.0));
        assert_eq!(l.placement(Side::Top).map(|p| p.width), Some(96));
    }

    #[test]
    fn bad_sets_of_sides_are_refused() {
        assert_eq!(
            layout(&[size(Side::Top, 5, 5, None)], 4, None),
            Err(FatcrossError::NoObverse)
        );
        let twice = [
            size(Side::Obverse, 5, 5, None),
            size(Side::Obverse, 5, 5, None),
        ];
        assert_eq!(
            layout(&twice, 4, None),
            Err(FatcrossError::Duplicate(Side::Obverse))
        );
        let empty = [size(Side::Obverse, 0, 5, None)];
        assert!(matches!(
            layout(&empty, 4, None),
            Err(FatcrossError::Empty { .. })
        ));
        let bad = [size(Side::Obverse, 5, 5, Some(-1.0))];
        assert!(matches!(
            layout(&bad, 4, None),
            Err(FatcrossError::BadScale { .. })
        ));
        let huge = [size(Side::Obverse, MAX_SIDE_PX, 5, None)];
        assert!(matches!(
            layout(&huge, 4, None),
            Err(FatcrossError::TooLarge { .. })
        ));
    }

    #[test]
    fn the_footer_goes_below_and_widens_a_narrow_canvas() {
        let l = layout(&[size(Side::Obverse, 40, 30, None)], 4, None).expect("layout");
        assert_eq!((l.width, l.height), (48, 38));
        let f = l.clone().with_footer(20, 10);
        assert_eq!(
            f.footer,
            Rect {
                x: 4,
                y: 38,
                width: 40,
                height: 10
            }
        );
        assert_eq!((f.width, f.height), (48, 52));
        let wide = l.with_footer(100, 10);
        assert_eq!(wide.width, 108);
        assert_eq!(wide.placements[0].x, 4 + 30);
    }

    #[test]
    fn turning_maps_corners_as_documented() {
        // A 3x2 image: top-left (0,0) ... bottom-right (2,1).
        let (w, h) = (3, 2);
        // Clockwise: the top-left goes to the top-right.
        assert_eq!(Rotation::Clockwise.source(1, 0, w, h), (0, 0));
        assert_eq!(Rotation::Clockwise.source(0, 0, w, h), (0, 1));
        assert_eq!(Rotation::Clockwise.source(0, 2, w, h), (2, 1));
        // Counter-clockwise: the top-left goes to the bottom-left.
        assert_eq!(Rotation::CounterClockwise.source(0, 2, w, h), (0, 0));
        assert_eq!(Rotation::CounterClockwise.source(1, 0, w, h), (2, 1));
        // The obverse-facing (bottom) row of a left edge ends up on its right.
        assert_eq!(Rotation::CounterClockwise.source(1, 1, w, h).1, 1);
    }

    #[test]
    fn pasting_turns_and_places_the_pixels() {
        let src: Vec<u8> = (0..6u8).flat_map(|v| [v, v, v]).collect(); // 3x2
        let p = Placement {
            side: Side::Right,
            x: 1,
            y: 1,
            scaled_width: 3,
            scaled_height: 2,
            scale: 1.0,
            rotation: Rotation::Clockwise,
            width: 2,
            height: 3,
        };
        let mut canvas = vec![255u8; 4 * 5 * 3];
        paste_rgb8(&mut canvas, 4, &src, &p);
        let at = |x: usize, y: usize| canvas[(y * 4 + x) * 3];
        // Clockwise: rows of the turned image are the source's columns, bottom up.
        assert_eq!([at(1, 1), at(2, 1)], [3, 0]);
        assert_eq!([at(1, 2), at(2, 2)], [4, 1]);
        assert_eq!([at(1, 3), at(2, 3)], [5, 2]);
        assert_eq!([at(0, 0), at(3, 4), at(0, 1)], [255, 255, 255]);
    }

    #[test]
    fn scale_bars_are_round_lengths() {
        assert_eq!(scale_bar(0.05, 300), Some((10.0, 200)));
        assert_eq!(scale_bar(0.05, 199), Some((5.0, 100)));
        assert_eq!(scale_bar(0.5, 100), Some((50.0, 100)));
        assert_eq!(scale_bar(f64::NAN, 100), None);
        assert_eq!(scale_label(10.0), "1 cm");
        assert_eq!(scale_label(20.0), "2 cm");
        assert_eq!(scale_label(5.0), "5 mm");
        assert_eq!(scale_label(0.2), "0.2 mm");
        assert_eq!(Side::from_name("Left edge"), Some(Side::Left));
        assert_eq!(Side::from_name("Obverse"), Some(Side::Obverse));
        assert_eq!(Side::from_name("lid"), None);
    }
}

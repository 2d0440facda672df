//! Deep Zoom (DZI) image pyramids, built from rows as they arrive.
//!
//! The DZI layout (what OpenSeadragon reads): level `L` of `0..=max` is the
//! image shrunk by `2^(max - L)` (each level `ceil(previous / 2)`), level
//! `max` is the image itself and level 0 is one pixel. Each level is cut into
//! `tile_size` squares; a tile also carries `overlap` pixels of each
//! neighbour, so a viewer can filter across tile edges.
//!
//! [`PyramidBuilder`] takes the full-resolution image one row at a time and
//! hands out every tile of every level as soon as its rows are in, holding
//! only about `tile_size + 2 * overlap` rows per level: a 24 MP map is tiled
//! in a few megabytes.

/// The shape of a pyramid: the full image's size and the tiling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PyramidGeometry {
    pub width: usize,
    pub height: usize,
    pub tile_size: usize,
    pub overlap: usize,
}

/// A tile's place: level, column, row, and its pixel rectangle in the level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileRect {
    pub level: usize,
    pub col: usize,
    pub row: usize,
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

impl TileRect {
    #[must_use]
    pub fn width(&self) -> usize {
        self.x1 - self.x0
    }

    #[must_use]
    pub fn height(&self) -> usize {
        self.y1 - self.y0
    }
}

/// One tile's pixels, row-major, `rect.width() * rect.height()` of them.
#[derive(Debug, Clone, PartialEq)]
pub struct Tile<P> {
    pub rect: TileRect,
    pub pixels: Vec<P>,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum PyramidError {
    #[error("an image of {0}x{1} pixels has nothing to tile")]
    Empty(usize, usize),
    #[error("a tile size of {0} is too small (at least 1, and larger than twice the overlap {1} is sensible)")]
    TileSize(usize, usize),
    #[error("row {row} has {got} pixels, not the image's width {want}")]
    RowWidth { row: usize, got: usize, want: usize },
    #[error("row {0} is past the image's last row")]
    TooManyRows(usize),
    #[error("the image ended after {got} of its {want} rows")]
    TooFewRows { got: usize, want: usize },
}

impl PyramidGeometry {
    /// Checks the sizes.
    pub fn new(
        width: usize,
        height: usize,
        tile_size: usize,
        overlap: usize,
    ) -> Result<Self, PyramidError> {
        if width == 0 || height == 0 {
            return Err(PyramidError::Empty(width, height));
        }
        if tile_size == 0 || tile_size <= overlap {
            return Err(PyramidError::TileSize(tile_size, overlap));
        }
        Ok(Self {
            width,
            height,
            tile_size,
            overlap,
        })
    }

    /// The highest level: the full image (`ceil(log2(max(w, h)))`).
    #[must_use]
    pub fn max_level(&self) -> usize {
        let m = self.width.max(self.height);
        (usize::BITS - (m - 1).leading_zeros()) as usize
    }

    /// A level's size in pixels.
    #[must_use]
    pub fn level_size(&self, level: usize) -> (usize, usize) {
        let shift = self.max_level().saturating_sub(level);
        let shrink = |v: usize| {
            let mut v = v;
            for _ in 0..shift {
                v = v.div_ceil(2);
            }
            v
        };
        (shrink(self.width), shrink(self.height))
    }

    /// Columns and rows of tiles at a level.
    #[must_use]
    pub fn tiles(&self, level: usize) -> (usize, usize) {
        let (w, h) = self.level_size(level);
        (w.div_ceil(self.tile_size), h.div_ceil(self.tile_size))
    }

    /// The span `[start, end)` of tile `index` along a side of `len` pixels.
    fn span(&self, index: usize, len: usize) -> (usize, usize) {
        let t = self.tile_size;
        let start = (index * t).saturating_sub(if index > 0 { self.overlap } else { 0 });
        let end = ((index + 1) * t + self.overlap).min(len);
        (start, end)
    }

    /// The pixels of tile (`col`, `row`) of `level`, overlap included.
    #[must_use]
    pub fn tile_rect(&self, level: usize, col: usize, row: usize) -> TileRect {
        let (w, h) = self.level_size(level);
        let (x0, x1) = self.span(col, w);
        let (y0, y1) = self.span(row, h);
        TileRect {
            level,
            col,
            row,
            x0,
            y0,
            x1,
            y1,
        }
    }

    /// The DZI descriptor (`NAME.dzi`) for tiles in `format` (`png`, `jpg`).
    #[must_use]
    pub fn dzi_xml(&self, format: &str) -> String {
        format!(
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<Image xmlns=\"http://schemas.microsoft.com/deepzoom/2008\" Format=\"{format}\" Overlap=\"{}\" TileSize=\"{}\">\n  <Size Width=\"{}\" Height=\"{}\"/>\n</Image>\n",
            self.overlap, self.tile_size, self.width, self.height
        )
    }
}

/// How pixels of a level become one pixel of the next: the up-to-four
/// pixels of a 2x2 block (fewer at an odd right or bottom edge).
pub trait Reduce: Copy {
    #[must_use]
    fn reduce(block: &[Self]) -> Self;
}

/// Linear RGB: the mean.
impl Reduce for [f32; 3] {
    fn reduce(block: &[Self]) -> Self {
        let mut acc = [0.0f32; 3];
        for p in block {
            for k in 0..3 {
                acc[k] += p[k];
            }
        }
        let n = block.len().max(1) as f32;
        acc.map(|c| c / n)
    }
}

/// A unit normal, or `None` where undefined: the mean of the defined ones,
/// renormalised.
impl Reduce for Option<[f32; 3]> {
    fn reduce(block: &[Self]) -> Self {
        let mut acc = [0.0f32; 3];
        for n in block.iter().flatten() {
            for k in 0..3 {
                acc[k] += n[k];
            }
        }
        let len = (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]).sqrt();
        (len > 0.0 && len.is_finite()).then(|| acc.map(|c| c / len))
    }
}

/// One level's rows in flight.
#[derive(Debug)]
struct LevelState<P> {
    level: usize,
    width: usize,
    height: usize,
    /// Rows `first_row..first_row + rows.len()`.
    rows: std::collections::VecDeque<Vec<P>>,
    first_row: usize,
    received: usize,
    /// The next tile row to hand out.
    next_tile_row: usize,
    /// An even row waiting for its partner, to make a row of the level below.
    pending: Option<Vec<P>>,
}

/// Builds every tile of a pyramid from the full image's rows, top to bottom.
#[derive(Debug)]
pub struct PyramidBuilder<P> {
    geometry: PyramidGeometry,
    /// Index = level.
    levels: Vec<LevelState<P>>,
}

impl<P: Reduce> PyramidBuilder<P> {
    #[must_use]
    pub fn new(geometry: PyramidGeometry) -> Self {
        let levels = (0..=geometry.max_level())
            .map(|level| {
                let (width, height) = geometry.level_size(level);
                LevelState {
                    level,
                    width,
                    height,
                    rows: std::collections::VecDeque::new(),
                    first_row: 0,
                    received: 0,
                    next_tile_row: 0,
                    pending: None,
                }
            })
            .collect();
        Self { geometry, levels }
    }

    #[must_use]
    pub fn geometry(&self) -> PyramidGeometry {
        self.geometry
    }

    /// Feeds the next full-resolution row; `emit` gets each completed row
    /// of tiles (all tiles of one level's tile row, left to right).
    pub fn push_row<E>(
        &mut self,
        row: Vec<P>,
        emit: &mut impl FnMut(Vec<Tile<P>>) -> Result<(), E>,
    ) -> Result<(), E>
    where
        E: From<PyramidError>,
    {
        let top = self.geometry.max_level();
        let l = &self.levels[top];
        if row.len() != l.width {
            return Err(PyramidError::RowWidth {
                row: l.received,
                got: row.len(),
                want: l.width,
            }
            .into());
        }
        if l.received >= l.height {
            return Err(PyramidError::TooManyRows(l.received).into());
        }
        self.push_at(top, row, emit)
    }

    fn push_at<E>(
        &mut self,
        level: usize,
        row: Vec<P>,
        emit: &mut impl FnMut(Vec<Tile<P>>) -> Result<(), E>,
    ) -> Result<(), E>
    where
        E: From<PyramidError>,
    {
        let geometry = self.geometry;
        let state = &mut self.levels[level];
        let y = state.received;
        state.received += 1;
        // The level below gets a row from every pair (or a last lone row).
        let down = if level > 0 {
            if y.is_multiple_of(2) && y + 1 < state.height {
                state.pending = Some(row.clone());
                None
            } else {
                let upper = state.pending.take();
                Some(reduce_rows(upper.as_deref(), &row))
            }
        } else {
            None
        };
        state.rows.push_back(row);
        emit_ready(&geometry, state, emit)?;
        if let Some(r) = down {
            self.push_at(level - 1, r, emit)?;
        }
        Ok(())
    }

    /// Checks that every row came; every tile has then been handed out.
    pub fn finish(self) -> Result<(), PyramidError> {
        let top = &self.levels[self.geometry.max_level()];
        if top.received != top.height {
            return Err(PyramidError::TooFewRows {
                got: top.received,
                want: top.height,
            });
        }
        Ok(())
    }
}

fn reduce_rows<P: Reduce>(upper: Option<&[P]>, lower: &[P]) -> Vec<P> {
    let w = lower.len();
    (0..w.div_ceil(2))
        .map(|x| {
            let (a, b) = (2 * x, (2 * x + 1).min(w - 1));
            let mut block = [lower[a]; 4];
            let mut n = 0;
            for r in upper.into_iter().chain(std::iter::once(lower)) {
                block[n] = r[a];
                n += 1;
                if b != a {
                    block[n] = r[b];
                    n += 1;
                }
            }
            P::reduce(&block[..n])
        })
        .collect()
}

/// Hands out the tile rows of `state` whose rows are all in, and drops the
/// rows no later tile needs.
fn emit_ready<P: Reduce, E>(
    geometry: &PyramidGeometry,
    state: &mut LevelState<P>,
    emit: &mut impl FnMut(Vec<Tile<P>>) -> Result<(), E>,
) -> Result<(), E> {
    let (cols, tile_rows) = geometry.tiles(state.level);
    while state.next_tile_row < tile_rows {
        let r = state.next_tile_row;
        let first = geometry.tile_rect(state.level, 0, r);
        if state.received < first.y1 {
            break;
        }
        let tiles = (0..cols)
            .map(|c| {
                let rect = geometry.tile_rect(state.level, c, r);
                let mut pixels = Vec::with_capacity(rect.width() * rect.height());
                for y in rect.y0..rect.y1 {
                    let row = &state.rows[y - state.first_row];
                    pixels.extend_from_slice(&row[rect.x0..rect.x1]);
                }
                Tile { rect, pixels }
            })
            .collect();
        emit(tiles)?;
        state.next_tile_row += 1;
        // Rows above the next tile row's first (overlap included) are done.
        let keep_from = if r + 1 < tile_rows {
            geometry.tile_rect(state.level, 0, r + 1).y0
        } else {
            state.received
        };
        while state.first_row < keep_from && !state.rows.is_empty() {
            state.rows.pop_front();
            state.first_row += 1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq)]
    struct V(f64);
    impl Reduce for V {
        fn reduce(block: &[Self]) -> Self {
            V(block.iter().map(|v| v.0).sum::<f64>() / block.len() as f64)
        }
    }

    fn build(w: usize, h: usize, t: usize, o: usize) -> (PyramidGeometry, Vec<Tile<V>>, usize) {
        let g = PyramidGeometry::new(w, h, t, o).unwrap();
        let mut b = PyramidBuilder::<V>::new(g);
        let mut tiles = Vec::new();
        let mut peak_rows = 0;
        for y in 0..h {
            let row = (0..w).map(|x| V((y * 1000 + x) as f64)).collect();
            b.push_row(row, &mut |ts: Vec<Tile<V>>| -> Result<(), PyramidError> {
                tiles.extend(ts);
                Ok(())
            })
            .unwrap();
            peak_rows = peak_rows.max(b.levels.iter().map(|l| l.rows.len()).max().unwrap());
        }
        b.finish().unwrap();
        (g, tiles, peak_rows)
    }

    #[test]
    fn levels_follow_the_dzi_rule() {
        let g = PyramidGeometry::new(1600, 1200, 256, 1).unwrap();
        assert_eq!(g.max_level(), 11);
        assert_eq!(g.level_size(11), (1600, 1200));
        assert_eq!(g.level_size(10), (800, 600));
        assert_eq!(g.level_size(0), (1, 1));
        let g = PyramidGeometry::new(5, 3, 2, 0).unwrap();
        assert_eq!(g.max_level(), 3);
        assert_eq!(g.level_size(2), (3, 2));
        assert_eq!(g.level_size(1), (2, 1));
        assert_eq!(PyramidGeometry::new(1, 1, 4, 1).unwrap().max_level(), 0);
        assert!(PyramidGeometry::new(0, 3, 4, 1).is_err());
        assert!(PyramidGeometry::new(3, 3, 1, 1).is_err());
        let r = PyramidGeometry::new(600, 300, 256, 1)
            .unwrap()
            .tile_rect(10, 1, 0);
        assert_eq!((r.x0, r.x1, r.y0, r.y1), (255, 513, 0, 257));
    }

    #[test]
    fn every_tile_comes_once_with_the_right_pixels() {
        for (w, h, t, o) in [(37, 23, 8, 1), (64, 64, 16, 0), (5, 9, 2, 1), (1, 1, 4, 1)] {
            let (g, tiles, peak) = build(w, h, t, o);
            let expected: usize = (0..=g.max_level())
                .map(|l| g.tiles(l).0 * g.tiles(l).1)
                .sum();
            assert_eq!(tiles.len(), expected, "{w}x{h}");
            let mut seen = std::collections::HashSet::new();
            for tile in &tiles {
                let r = tile.rect;
                assert!(seen.insert((r.level, r.col, r.row)));
                assert_eq!(r, g.tile_rect(r.level, r.col, r.row));
                assert_eq!(tile.pixels.len(), r.width() * r.height());
                if r.level == g.max_level() {
                    for y in r.y0..r.y1 {
                        for x in r.x0..r.x1 {
                            let v = tile.pixels[(y - r.y0) * r.width() + (x - r.x0)];
                            assert_eq!(v.0, (y * 1000 + x) as f64);
                        }
                    }
                }
            }
            assert!(peak <= t + 2 * o + 2, "{peak} rows held for tiles of {t}");
        }
    }

    #[test]
    fn a_lower_level_is_the_mean_of_its_blocks() {
        let (g, tiles, _) = build(5, 3, 8, 0);
        let lvl = g.max_level() - 1;
        let t = tiles.iter().find(|t| t.rect.level == lvl).unwrap();
        assert_eq!((t.rect.width(), t.rect.height()), (3, 2));
        // Top-left block: rows 0-1, columns 0-1.
        assert_eq!(t.pixels[0].0, (0.0 + 1.0 + 1000.0 + 1001.0) / 4.0);
        // Right edge: column 4 alone, rows 0-1.
        assert_eq!(t.pixels[2].0, (4.0 + 1004.0) / 2.0);
        // Bottom edge: row 2 alone.
        assert_eq!(t.pixels[3].0, (2000.0 + 2001.0) / 2.0);
        assert_eq!(t.pixels[5].0, 2004.0);
    }

    #[test]
    fn normals_average_the_defined_and_renormalise() {
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let n =
            <Option<[f32; 3]> as Reduce>::reduce(&[Some([s, 0.0, s]), None, Some([-s, 0.0, s])]);
        assert_eq!(n, Some([0.0, 0.0, 1.0]));
        assert_eq!(<Option<[f32; 3]> as Reduce>::reduce(&[None, None]), None);
    }

    #[test]
    fn wrong_rows_are_refused() {
        let g = PyramidGeometry::new(4, 2, 2, 0).unwrap();
        let mut b = PyramidBuilder::<V>::new(g);
        let mut sink = |_: Vec<Tile<V>>| -> Result<(), PyramidError> { Ok(()) };
        assert_eq!(
            b.push_row(vec![V(0.0); 3], &mut sink),
            Err(PyramidError::RowWidth {
                row: 0,
                got: 3,
                want: 4
            })
        );
        b.push_row(vec![V(0.0); 4], &mut sink).unwrap();
        assert_eq!(
            b.finish(),
            Err(PyramidError::TooFewRows { got: 1, want: 2 })
        );
    }
}

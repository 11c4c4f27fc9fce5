//! Product sampling: environment x clamped cosine, tabulated per bin of normals.
//!
//! **Domain.** `u` in `[0,1)^2` maps to a unit direction of the *map's* frame (Mitsuba's `envmap`
//! frame: `d = (sin phi sin theta, cos theta, -cos phi sin theta)`, `theta = pi v`, `phi = 2 pi u`).
//! **Measure.** Solid angle. **Inverse.** None: `u` is spent by alias tables, which have no continuous
//! inverse, and no caller needs one.
//!
//! **What is sampled.** Mitsuba's own radiance: the map's luminance `L` as `envmap` looks it up, bilinear
//! between texel centres (rows at `v = i / (H-1)`, columns at `u = (j + 1/2) / W`, periodic in `u`).
//! The cells of that lookup (`(H-1) x W` *patches*, each a bilinear function of its four corner texels)
//! are the leaves: inside a patch a sample follows `bilinear(L sin(theta))` exactly (as `envmap`'s own
//! warp does), so a sun is sampled in proportion to the radiance the renderer sees.
//!
//! **Two levels.** Patches are grouped into *cells*, a grid of `cell_rows x 2 cell_rows` blocks of
//! patches (fewer for small maps). A sample picks a cell by the product `L x lobe` for its normal, then
//! a patch inside the cell by `L` alone (the lobe varies little across a cell), then a point in the patch.
//!
//! **Normal bins.** Normals are binned on a cube map of `bins x bins` cells per face (plus one bin for
//! "no normal", where the lobe is 1). Each bin's lobe ([`BinLobe::weight`]) is a quarter
//! ([`LOBE_BOUND_SHARE`]) of the smallest upper bound of the clamped cosine `max(0, n.w)` over the
//! bin's normals `n` (`cos(max(0, angle(n_b, w) - delta_b))`, `n_b` the bin's centre, `delta_b` its
//! angular radius) plus three quarters of the centre's cosine smoothed over the bin: the bound alone
//! spends samples just below the horizon of most of the bin's normals. Zero past `pi/2 + delta_b`.
//! So for every normal of the bin, `L cos / pdf` is at most `1 / LOBE_BOUND_SHARE` times the cell's
//! spread of `L` alone: no direction in front of the surface is starved, and a sun behind it gets only
//! what the clamps below give it.
//!
//! **Compensation** (`compensation = c`, MIS compensation). A cell's weight is
//! `W_b(cell) = sum over its groups g of max(0, L_g - kappa_b) lobe_b(g)` (`L_g` the group's radiance,
//! a few patches), with `kappa_b = c E_b / Lambda_b` the fraction `c` of the lobe-weighted mean
//! radiance (`E_b = int L lobe_b`, `Lambda_b = int lobe_b`). Under the balance heuristic with one
//! cosine-distributed BSDF sample, the combined density is proportional to `L cos` when light sampling
//! follows `cos max(0, L - E / (2 pi))`, i.e. `c = 1/2`: the light sampler need only add what BSDF
//! sampling lacks. The weights are 0 where the sky is dim; the seed's rules keep every cell sampled.
//! The clamp is per group, as Mitsuba's `mis_compensation` clamps per texel: the first design summed
//! `L - kappa` signed over the whole cell, so that a light smaller than a cell could be cancelled by its
//! dim neighbours and left to the clamps' share; with the default compensation it lost to this one
//! by 6-18 % of relMSE on nine scenes and was level on the tenth (docs/PRODUCT.md).
//!
//! **The seed's rules.** Cell probabilities come from a kd-tree over the cell grid (split at the middle
//! of the longer side): a node whose weight is not positive (at most `TAU` of its children's absolute
//! sum) stops, and its mass is spread uniformly in solid angle over its cells; otherwise the split
//! probability `W(first) / W(node)` is clamped to `[eps, 1-eps]`. Every cell gets a positive probability,
//! every patch with radiance a positive one, so the estimator is unbiased for any integrand.
//!
//! **PDF.** `pdf(w) = P_b(cell) / (M_cell 2 pi^2) bilinear(q)(fx, fy) / sin(theta)`, with `q` the patch's
//! corners `(|L| / peak + 1e-7) sin(theta)` (the floor keeps black cells sampled), `M_cell` the cell's
//! mass and `2 pi^2` the Jacobian of `(u, v)`. Towards a pole both factors vanish alike and the
//! quotient is taken in a form that stays finite. `sample` returns `pdf` of the direction it made, so
//! the two agree bit for bit.
//!
//! **Cost.** `sample`: four table reads (cell alias slot, patch alias slot, the patch's two corner
//! pairs), then `pdf`'s: three (the cell's density factor, two corner pairs), independent of the map's
//! size and of the depth of any tree. **Memory.** Per bin and cell 20 bytes, per patch slot 12, per
//! texel 8 (f64; the Dr.Jit copies in float32 take 8, 8 and 8: per bin and cell a word packing the
//! threshold's lattice index with the alias, and the density).

use crate::error::{ArgError, Result};
use crate::warp::EDGE_GUARD;
use rayon::prelude::*;
use std::f64::consts::{FRAC_PI_2, PI};
use std::sync::Arc;

/// A kd-node stops when its weight is at most this fraction of its children's absolute sum: below it,
/// rounding could flip its sign.
pub const TAU: f64 = 1e-9;

/// Largest `bins` (cube-map cells per face side): `6 bins^2 + 1` tables.
pub const MAX_BINS: usize = 32;

/// Largest `cell_rows`: `2 cell_rows^2` cells per bin.
pub const MAX_CELL_ROWS: usize = 128;

/// Patch groups per cell side used to integrate the lobe over a cell (the lobe at each group's
/// radiance-weighted centre).
const GROUPS: usize = 4;

/// The texel weights' floor, relative to the peak luminance: black cells stay sampled.
pub const FLOOR: f64 = 1e-7;

/// Largest `u` below 1 in f64.
const ONE_MINUS_EPS: f64 = 1.0 - f64::EPSILON / 2.0;

/// The product warp of one environment map.
#[derive(Clone, Debug)]
pub struct ProductWarp {
    bins: usize,
    shape: LobeShape,
    epsilon: f64,
    compensation: f64,
    /// What the warp takes from the map alone, shared with the warps of other lobes ([`Self::for_lobe`]).
    map: Arc<MapTables>,
    /// Per bin and cell slot: alias threshold, alias, and the cell's probability over its mass and
    /// `2 pi^2` (so that the density is this times the texels' bilinear over `sin(theta)`).
    cell_q: Vec<f64>,
    cell_alias: Vec<u32>,
    cell_density: Vec<f64>,
    /// The batch kernels' float32 tables (`crate::kernels::product`), built on first use.
    kernel: std::sync::OnceLock<crate::kernels::product::ProductTables>,
}

/// The part of a product warp that depends on the map alone: the lookup grid and its cells, the
/// patches' alias tables and texel weights, and the groups of patches that carry a lobe. Warps of
/// one map with other lobes share it ([`ProductWarp::for_lobe`]): on a 4096 x 2048 map it is 0.3 s of
/// a warp's 0.4 s build on two cores and 160 of its 180 MiB.
#[derive(Debug)]
struct MapTables {
    /// Lookup rows (`max(H, 2)`) and columns (`W`); patches are `(rows - 1) x cols`.
    rows: usize,
    cols: usize,
    /// Patches per cell along rows and columns, and cells along rows and columns.
    cell_h: usize,
    cell_w: usize,
    cells_r: usize,
    cells_c: usize,
    /// Alias slots: a power of two at least the cell count / the patches per cell.
    cell_slots: usize,
    patch_slots: usize,
    /// Per cell and patch slot: alias threshold and alias (slot `s` is patch `(s / cell_w, s % cell_w)`
    /// of the cell).
    patch_q: Vec<f64>,
    patch_alias: Vec<u32>,
    /// Per lookup row, `cols + 1` texel weights `(|L| / peak + FLOOR) sin(theta)`, the last column
    /// repeating the first (periodic `u`): patch `(r, j)` has corners `(r, j), (r, j+1), (r+1, j),
    /// (r+1, j+1)`.
    texels: Vec<f64>,
    /// Per cell: its mass (its patches' texel weights), its groups with their angular radii (and those
    /// radii smoothed), the cone that holds them, and its solid angle.
    mass: Vec<f64>,
    groups: Vec<Vec<Group>>,
    group_angles: Vec<Vec<(Angle, Angle)>>,
    cones: Vec<CellCone>,
    solid_angle: Vec<f64>,
}

impl ProductWarp {
    /// Builds the warp of the `h x w` luminance `lum` (row-major, Mitsuba's lat-long layout, texel
    /// values as `envmap` stores them).
    pub fn new(lum: &[f64], h: usize, w: usize, bins: usize, cell_rows: usize, epsilon: f64, compensation: f64) -> Result<Self> {
        Self::with_lobe(lum, h, w, bins, cell_rows, epsilon, compensation, LobeShape::Cosine)
    }

    /// [`Self::new`] for another lobe around the bins' axes: the clamped cosine around a normal
    /// ([`LobeShape::Cosine`]) or a glossy lobe around a reflection direction ([`LobeShape::Glossy`]).
    #[allow(clippy::too_many_arguments)]
    pub fn with_lobe(lum: &[f64], h: usize, w: usize, bins: usize, cell_rows: usize, epsilon: f64, compensation: f64, shape: LobeShape) -> Result<Self> {
        check_shape(shape)?;
        if h == 0 || w == 0 || lum.len() != h * w {
            return Err(ArgError::new("luminance", format!("{} values do not form a non-empty {h} x {w} image", lum.len())));
        }
        if let Some((i, v)) = lum.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ArgError::new("luminance", format!("texel {} (row {}, column {}) is {v}; all must be finite", i, i / w, i % w)));
        }
        if !(1..=MAX_BINS).contains(&bins) {
            return Err(ArgError::new("bins", format!("{bins} is outside 1..={MAX_BINS}")));
        }
        if !(1..=MAX_CELL_ROWS).contains(&cell_rows) {
            return Err(ArgError::new("cell_rows", format!("{cell_rows} is outside 1..={MAX_CELL_ROWS}")));
        }
        if !(epsilon >= 1e-6 && epsilon <= 0.5) {
            return Err(ArgError::new("epsilon", format!("{epsilon:?} is outside [1e-6, 1/2]")));
        }
        if !(compensation >= 0.0 && compensation < 1.0) {
            return Err(ArgError::new("compensation", format!("{compensation:?} is outside [0, 1)")));
        }
        let map = Arc::new(MapTables::new(lum, h, w, cell_rows));
        Ok(Self::of_map(map, bins, epsilon, compensation, shape))
    }

    /// The warp of the same map, bins, epsilon and compensation for the lobe `shape`. It shares this
    /// warp's map tables (built once, held once), so that the warps of several lobes cost one map's
    /// build and memory and a lobe's cell tables each; it is the warp [`Self::with_lobe`] builds.
    pub fn for_lobe(&self, shape: LobeShape) -> Result<Self> {
        check_shape(shape)?;
        Ok(Self::of_map(Arc::clone(&self.map), self.bins, self.epsilon, self.compensation, shape))
    }

    /// Whether the two warps share their map tables ([`Self::for_lobe`]).
    pub fn shares_map(&self, other: &ProductWarp) -> bool {
        Arc::ptr_eq(&self.map, &other.map)
    }

    /// The per-lobe part: each bin's cell weights, kd-tree and alias table.
    fn of_map(map: Arc<MapTables>, bins: usize, epsilon: f64, compensation: f64, shape: LobeShape) -> Self {
        // Per bin: cell weights (lobe x compensated radiance), the seed's kd-tree, an alias table.
        let m = &*map;
        let (cells_r, cells_c, cell_slots) = (m.cells_r, m.cells_c, m.cell_slots);
        let ncells = cells_r * cells_c;
        let nbins = 6 * bins * bins + 1;
        let group_count: usize = m.groups.iter().map(Vec::len).sum();
        let per_bin: Vec<(Vec<f64>, Vec<u32>, Vec<f64>)> = (0..nbins)
            .into_par_iter()
            .map(|b| {
                let lobe = BinLobe::of(b, bins).with_shape(shape);
                let (delta, delta_s) = (Angle::of(lobe.delta), Angle::of(LOBE_SMOOTHING * lobe.delta));
                // A clamped cosine lobe is exactly 0 on a group beyond pi/2 + delta + its radius: a cell
                // whose whole cone lies there adds nothing (the sums below would add exact zeros).
                let zero_beyond = (lobe.shape == LobeShape::Cosine && !lobe.constant).then_some(delta);
                // The lobe at every group (0 for the cells passed over), and the lobe-weighted sums of
                // radiance and solid angle that give kappa.
                let (mut e, mut lam) = (0.0, 0.0);
                let mut lobe_at = Vec::with_capacity(group_count);
                for ((groups, angles), cone) in m.groups.iter().zip(&m.group_angles).zip(&m.cones) {
                    if zero_beyond.is_some_and(|d| cone.behind(lobe.centre, d)) {
                        lobe_at.resize(lobe_at.len() + groups.len(), 0.0);
                        continue;
                    }
                    for (g, &(r, r_s)) in groups.iter().zip(angles) {
                        let lobe_w = lobe.weight_from(dot(lobe.centre, g.centroid), delta.plus(r), delta_s.plus(r_s));
                        e += g.radiance * lobe_w;
                        lam += g.solid_angle * lobe_w;
                        lobe_at.push(lobe_w);
                    }
                }
                let kappa = if lobe.constant || !(lam > 0.0) { 0.0 } else { compensation * e / lam };
                let mut at = lobe_at.iter();
                let weights: Vec<f64> = m
                    .groups
                    .iter()
                    .map(|groups| groups.iter().zip(&mut at).map(|(g, &lobe_w)| compensated(g.radiance, kappa * g.solid_angle) * lobe_w).sum())
                    .collect();
                let mut prob = vec![0.0; cell_slots];
                kd_masses(&weights, &m.solid_angle, cells_c, (0, cells_r, 0, cells_c), 1.0, epsilon, &mut prob);
                let (q, alias) = lattice_alias_table(&prob);
                let realised = alias_probabilities(&q, &alias);
                (q, alias, realised)
            })
            .collect();
        let mut cell_q = Vec::with_capacity(nbins * cell_slots);
        let mut cell_alias = Vec::with_capacity(nbins * cell_slots);
        let mut cell_density = Vec::with_capacity(nbins * cell_slots);
        for (q, a, p) in per_bin {
            cell_q.extend(q);
            cell_alias.extend(a);
            // P(cell) / (the cell's mass x 2 pi^2): times a texel bilinear over sin(theta), the density.
            cell_density.extend(p.iter().enumerate().map(|(k, p)| if k < ncells { p / (m.mass[k] * 2.0 * PI * PI) } else { 0.0 }));
        }
        Self { bins, shape, epsilon, compensation, map, cell_q, cell_alias, cell_density, kernel: Default::default() }
    }

    /// A direction (map frame) for the unit normal `n` (map frame; zero for "no normal") and `u`, and
    /// its PDF (that of [`Self::pdf`] at the returned direction).
    pub fn sample(&self, n: [f64; 3], u: [f64; 2]) -> ([f64; 3], f64) {
        let b = bin_of(n, self.bins);
        let base = b * self.map.cell_slots;
        let (cell, ux) = alias_pick(&self.cell_q[base..base + self.map.cell_slots], &self.cell_alias[base..base + self.map.cell_slots], u[0]);
        let pbase = cell * self.map.patch_slots;
        let (slot, uy) = alias_pick(&self.map.patch_q[pbase..pbase + self.map.patch_slots], &self.map.patch_alias[pbase..pbase + self.map.patch_slots], u[1]);
        let r = (cell / self.map.cells_c) * self.map.cell_h + slot / self.map.cell_w;
        let j = (cell % self.map.cells_c) * self.map.cell_w + slot % self.map.cell_w;
        let (fx, fy) = sample_bilinear(&self.corners(r, j), ux, uy);
        let mut d = self.patch_point(r, j, fx, fy);
        let (r2, j2, _, _) = self.patch_of(d);
        if (r2, j2) != (r, j) {
            // Rounding put the point on a neighbour (whose cell may have another density): move it
            // inside its own patch.
            d = self.patch_point(r, j, fx.clamp(EDGE_GUARD, 1.0 - EDGE_GUARD), fy.clamp(EDGE_GUARD, 1.0 - EDGE_GUARD));
        }
        (d, self.pdf_in_bin(b, d))
    }

    /// The direction at `(fx, fy)` in patch `(r, j)`.
    #[inline]
    fn patch_point(&self, r: usize, j: usize, fx: f64, fy: f64) -> [f64; 3] {
        let u = (j as f64 + 0.5 + fx) / self.map.cols as f64;
        direction_of_uv(u - u.floor(), (r as f64 + fy) / (self.map.rows - 1) as f64)
    }

    /// Density per unit solid angle at the unit direction `d` (map frame) for the normal `n`.
    pub fn pdf(&self, n: [f64; 3], d: [f64; 3]) -> f64 {
        self.pdf_in_bin(bin_of(n, self.bins), d)
    }

    #[inline]
    fn pdf_in_bin(&self, b: usize, d: [f64; 3]) -> f64 {
        let (r, j, fx, fy) = self.patch_of(d);
        let cell = (r / self.map.cell_h) * self.map.cells_c + j / self.map.cell_w;
        self.cell_density[b * self.map.cell_slots + cell] * over_sine(&self.corners(r, j), fx, fy, r, self.map.rows - 1)
    }

    /// Corners `(v00, v10, v01, v11)` of patch `(r, j)` (first index along `u`).
    #[inline]
    fn corners(&self, r: usize, j: usize) -> [f64; 4] {
        let (a, b) = (r * (self.map.cols + 1) + j, (r + 1) * (self.map.cols + 1) + j);
        [self.map.texels[a], self.map.texels[a + 1], self.map.texels[b], self.map.texels[b + 1]]
    }

    /// Patch `(r, j)` holding the direction `d` and the position `(fx, fy)` in it.
    #[inline]
    pub fn patch_of(&self, d: [f64; 3]) -> (usize, usize, f64, f64) {
        let (u, v) = uv_of(d);
        let x = u * self.map.cols as f64 - 0.5;
        let xf = x.floor();
        let j = (xf as i64).rem_euclid(self.map.cols as i64) as usize;
        let y = v * (self.map.rows - 1) as f64;
        let r = (y.floor().max(0.0) as usize).min(self.map.rows - 2);
        ((r), j, (x - xf).clamp(0.0, 1.0), (y - r as f64).clamp(0.0, 1.0))
    }

    #[inline]
    pub fn bins(&self) -> usize {
        self.bins
    }
    #[inline]
    pub fn shape(&self) -> LobeShape {
        self.shape
    }
    #[inline]
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }
    #[inline]
    pub fn compensation(&self) -> f64 {
        self.compensation
    }
    /// `(rows, cols)` of the lookup grid (patches are one fewer row).
    pub fn grid(&self) -> (usize, usize) {
        (self.map.rows, self.map.cols)
    }
    /// `(cell_h, cell_w, cells_r, cells_c, cell_slots, patch_slots)`.
    pub fn layout(&self) -> [usize; 6] {
        [self.map.cell_h, self.map.cell_w, self.map.cells_r, self.map.cells_c, self.map.cell_slots, self.map.patch_slots]
    }
    pub fn cell_q(&self) -> &[f64] {
        &self.cell_q
    }
    pub fn cell_alias(&self) -> &[u32] {
        &self.cell_alias
    }
    pub fn cell_density(&self) -> &[f64] {
        &self.cell_density
    }
    pub fn patch_q(&self) -> &[f64] {
        &self.map.patch_q
    }
    pub fn patch_alias(&self) -> &[u32] {
        &self.map.patch_alias
    }
    pub fn texels(&self) -> &[f64] {
        &self.map.texels
    }
    /// The map tables as the Dr.Jit walk reads them (`mitsuba_plugin/plugins/drjit_product.py`), in
    /// float32: per cell and patch slot the alias threshold and the alias (its value), and per texel
    /// of the `rows x cols` lookup grid the texel and its right neighbour (a patch's corners are then
    /// two pair reads). Made here, so that a large map's f64 tables need not be copied out first.
    pub fn drjit_map_tables(&self) -> (Vec<f32>, Vec<f32>) {
        let m = &*self.map;
        let patches = m.patch_q.iter().zip(&m.patch_alias).flat_map(|(&q, &a)| [q as f32, a as f32]).collect();
        let pairs = m.texels.chunks(m.cols + 1).flat_map(|row| row.windows(2).flat_map(|t| [t[0] as f32, t[1] as f32])).collect();
        (patches, pairs)
    }

    /// The batch kernels' float32 tables, built on the first call.
    pub fn kernel_tables(&self) -> &crate::kernels::product::ProductTables {
        self.kernel.get_or_init(|| crate::kernels::product::ProductTables::of(self))
    }
    /// Bytes of the f64 tables (the float32 copies a Dr.Jit walk keeps are about half), and of the
    /// batch kernels' float32 tables once built. The map's tables count in full for every warp that
    /// shares them ([`Self::for_lobe`]), though they are held once.
    pub fn table_bytes(&self) -> usize {
        20 * self.cell_q.len() + 12 * self.map.patch_q.len() + 8 * self.map.texels.len() + self.kernel.get().map_or(0, |t| t.bytes())
    }
}

impl MapTables {
    /// The map part of the warp of the `h x w` luminance `lum` (checked by the caller).
    fn new(lum: &[f64], h: usize, w: usize, cell_rows: usize) -> Self {
        // The lookup grid: envmap's rows at v = i / (H-1); maps of one or two rows are resampled to
        // three (the same bilinear function), so that each pole has a row of its own.
        let rows = h.max(3);
        let cols = w;
        let lookup = |i: usize, j: usize| -> f64 {
            let y = if h == 1 { 0.0 } else { i as f64 * (h - 1) as f64 / (rows - 1) as f64 };
            let (i0, f) = ((y.floor() as usize).min(h - 1), y - y.floor());
            let i1 = (i0 + 1).min(h - 1);
            lum[i0 * w + j % w].abs() * (1.0 - f) + lum[i1 * w + j % w].abs() * f
        };
        let (pr, pc) = (rows - 1, cols);
        let cell_h = pr.div_ceil(cell_rows.min(pr));
        let cell_w = pc.div_ceil((2 * cell_rows).min(pc));
        let (cells_r, cells_c) = (pr.div_ceil(cell_h), pc.div_ceil(cell_w));
        let ncells = cells_r * cells_c;
        let cell_slots = ncells.next_power_of_two();
        let patch_slots = (cell_h * cell_w).next_power_of_two();

        // Texel weights (|L| / peak + FLOOR) sin(theta) with a halo column (periodic u): a patch's
        // corners are two pairs of neighbours. The floor keeps black cells (and black maps) sampled,
        // uniformly in solid angle, at a 1e-7 share of the peak's density.
        let peak = lum.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let scale = if peak > 0.0 { 1.0 / peak } else { 0.0 };
        // Row sines and the patch centres' angles, once per row and column (a 4096 x 2048 map has 8M
        // patches; the build took a third longer computing them per patch).
        let row_sins: Vec<f64> = (0..=pr).map(|i| if i == 0 || i == pr { 0.0 } else { (PI * i as f64 / pr as f64).sin() }).collect();
        let row_sin = |i: usize| row_sins[i];
        let centres = PatchCentres {
            rows: (0..pr).map(|r| (PI * ((r as f64 + 0.5) / pr as f64)).sin_cos()).collect(),
            cols: (0..pc).map(|j| (2.0 * PI * ((j as f64 + 1.0) / pc as f64).fract()).sin_cos()).collect(),
        };
        let texels: Vec<f64> = (0..rows).flat_map(|i| (0..=cols).map(move |j| (lookup(i, j) * scale + FLOOR) * row_sin(i))).collect();
        let corners_of = |r: usize, j: usize| -> [f64; 4] {
            let t = &texels;
            let (a, b) = (r * (cols + 1) + j, (r + 1) * (cols + 1) + j);
            [t[a], t[a + 1], t[b], t[b + 1]]
        };
        let area = 1.0 / (pr * pc) as f64;
        let patch_mass = |r: usize, j: usize| {
            let c = corners_of(r, j);
            area * 0.25 * (c[0] + c[1] + c[2] + c[3])
        };
        let patch_area = |r: usize, _j: usize| area * 0.5 * (row_sin(r) + row_sin(r + 1));

        // Per cell: patch alias table, mass, and the groups that carry the lobe.
        struct CellData {
            q: Vec<f64>,
            alias: Vec<u32>,
            mass: f64,
            groups: Vec<Group>,
        }
        let cells: Vec<CellData> = (0..ncells)
            .into_par_iter()
            .map(|cell| {
                let (br, bc) = (cell / cells_c, cell % cells_c);
                let (r0, r1) = (br * cell_h, ((br + 1) * cell_h).min(pr));
                let (c0, c1) = (bc * cell_w, ((bc + 1) * cell_w).min(pc));
                let mut masses = vec![0.0; patch_slots];
                for r in r0..r1 {
                    for j in c0..c1 {
                        masses[(r - r0) * cell_w + (j - c0)] = patch_mass(r, j);
                    }
                }
                let (q, alias) = alias_table(&masses);
                let groups = cell_groups(r0, r1, c0, c1, pr, pc, &centres, patch_mass, patch_area);
                CellData { q, alias, mass: masses.iter().sum(), groups }
            })
            .collect();
        let mut patch_q = Vec::with_capacity(ncells * patch_slots);
        let mut patch_alias = Vec::with_capacity(ncells * patch_slots);
        for c in &cells {
            patch_q.extend_from_slice(&c.q);
            patch_alias.extend_from_slice(&c.alias);
        }
        let solid_angle: Vec<f64> = cells.iter().map(|c| c.groups.iter().map(|g| g.solid_angle).sum()).collect();
        let group_angles =
            cells.iter().map(|c| c.groups.iter().map(|g| (Angle::of(g.radius), Angle::of(LOBE_SMOOTHING * g.radius))).collect()).collect();
        let cones = cells.iter().map(|c| CellCone::of(&c.groups)).collect();
        let mass = cells.iter().map(|c| c.mass).collect();
        let groups = cells.into_iter().map(|c| c.groups).collect();
        MapTables {
            rows,
            cols,
            cell_h,
            cell_w,
            cells_r,
            cells_c,
            cell_slots,
            patch_slots,
            patch_q,
            patch_alias,
            texels,
            mass,
            groups,
            group_angles,
            cones,
            solid_angle,
        }
    }
}

/// A glossy lobe's sharpness in `(0, MAX_SHARPNESS]`.
fn check_shape(shape: LobeShape) -> Result<()> {
    if let LobeShape::Glossy { sharpness } = shape {
        if !(sharpness > 0.0 && sharpness <= MAX_SHARPNESS) {
            return Err(ArgError::new("lobe_sharpness", format!("{sharpness:?} is outside (0, {MAX_SHARPNESS}]")));
        }
    }
    Ok(())
}

/// A group of patches of one cell: its radiance (`int |L| dw`, up to a constant), its solid angle
/// (same constant), its radiance-weighted centre (a unit vector; the geometric centre where it is
/// black), and its angular radius around that centre.
#[derive(Clone, Copy, Debug)]
struct Group {
    radiance: f64,
    solid_angle: f64,
    centroid: [f64; 3],
    radius: f64,
}

/// A cone holding a cell's groups: every group's centroid lies within `radius - its own radius` of
/// `axis`, so a direction at least `pi/2 + delta + radius` from `axis` is at least `pi/2 + delta + r`
/// from each group, where a clamped cosine lobe of angular radius `delta` is 0 (`BinLobe::weight_from`).
#[derive(Clone, Copy, Debug)]
struct CellCone {
    axis: [f64; 3],
    /// The cone's radius plus `CONE_MARGIN` with its `(cos, sin)`, or `None` for a cone too wide to be
    /// behind anything.
    edge: Option<(f64, f64, f64)>,
}

/// Slack (radians) on every cone test, far above the rounding of the angles it compares (`acos` near 1
/// is good to 2e-8), so that a cell is passed over only where each group's lobe is exactly 0.
const CONE_MARGIN: f64 = 1e-6;

impl CellCone {
    fn of(groups: &[Group]) -> Self {
        let mut acc = [0.0; 3];
        for g in groups {
            (0..3).for_each(|k| acc[k] += g.centroid[k]);
        }
        let len = dot(acc, acc).sqrt();
        if groups.is_empty() || len.is_nan() || len <= 0.0 {
            return CellCone { axis: [0.0, 0.0, 1.0], edge: None };
        }
        let axis = acc.map(|v| v / len);
        let radius = groups.iter().map(|g| dot(axis, g.centroid).clamp(-1.0, 1.0).acos() + g.radius).fold(0.0, f64::max) + CONE_MARGIN;
        CellCone { axis, edge: (radius < FRAC_PI_2).then(|| (radius, radius.cos(), radius.sin())) }
    }

    /// Whether the whole cone lies beyond `pi/2 + delta` of the unit direction `n`: `angle(n, axis) >=
    /// pi/2 + delta + radius`, i.e. `n . axis <= -sin(delta + radius)` where `delta + radius < pi/2`.
    #[inline]
    fn behind(&self, n: [f64; 3], delta: Angle) -> bool {
        let Some((radius, c, s)) = self.edge else { return false };
        if delta.rad + radius >= FRAC_PI_2 {
            return false;
        }
        dot(n, self.axis) <= -(delta.sin * c + delta.cos * s)
    }
}

/// An angle with its cosine and sine, so that the lobe of a (bin, group) pair, whose angles are sums
/// of a bin's and a group's, needs no trigonometric call (the build evaluates 32K pairs per bin).
#[derive(Clone, Copy, Debug)]
pub struct Angle {
    pub rad: f64,
    pub cos: f64,
    pub sin: f64,
}

impl Angle {
    pub fn of(rad: f64) -> Self {
        let (sin, cos) = rad.sin_cos();
        Self { rad, cos, sin }
    }
    /// The sum of two angles.
    #[inline]
    fn plus(self, o: Angle) -> Angle {
        Angle { rad: self.rad + o.rad, cos: self.cos * o.cos - self.sin * o.sin, sin: self.sin * o.cos + self.cos * o.sin }
    }
}

/// `(sin, cos)` of the polar angle of each patch row's centre and of the azimuth of each patch
/// column's centre: patch `(r, j)`'s centre is `direction_of_uv((j + 1) / pc, (r + 1/2) / pr)`, bit
/// for bit.
struct PatchCentres {
    rows: Vec<(f64, f64)>,
    cols: Vec<(f64, f64)>,
}

/// Up to `GROUPS x GROUPS` groups of the patches `[r0, r1) x [c0, c1)`.
#[allow(clippy::too_many_arguments)]
fn cell_groups(
    r0: usize, r1: usize, c0: usize, c1: usize, pr: usize, pc: usize, centres: &PatchCentres, mass: impl Fn(usize, usize) -> f64,
    area: impl Fn(usize, usize) -> f64,
) -> Vec<Group> {
    let split = |a: usize, b: usize| -> Vec<(usize, usize)> {
        let n = (b - a).min(GROUPS);
        (0..n).map(|k| (a + k * (b - a) / n, a + (k + 1) * (b - a) / n)).collect()
    };
    let centre_of = |r: f64, j: f64| direction_of_uv(((j + 1.0) / pc as f64).fract(), r / pr as f64);
    let mut out = Vec::new();
    for (ra, rb) in split(r0, r1) {
        for (ca, cb) in split(c0, c1) {
            let (mut m, mut o, mut acc) = (0.0, 0.0, [0.0; 3]);
            for r in ra..rb {
                for j in ca..cb {
                    let (pm, pa) = (mass(r, j), area(r, j));
                    let ((st, ct), (sp, cp)) = (centres.rows[r], centres.cols[j]);
                    let d = [sp * st, ct, -cp * st];
                    m += pm;
                    o += pa;
                    (0..3).for_each(|k| acc[k] += pm * d[k]);
                }
            }
            let centre = centre_of(0.5 * (ra + rb) as f64, 0.5 * (ca + cb) as f64 - 0.5);
            let len = (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]).sqrt();
            let centroid = if len > 0.0 { [acc[0] / len, acc[1] / len, acc[2] / len] } else { centre };
            // Farthest of the rectangle's corners and edge midpoints (the rectangles are small: a few
            // degrees), with a 5 % margin.
            let mut cos_radius = 1.0f64;
            for fr in [0.0, 0.5, 1.0] {
                for fc in [0.0, 0.5, 1.0] {
                    let p = centre_of(ra as f64 + fr * (rb - ra) as f64, ca as f64 + fc * (cb - ca) as f64 - 0.5);
                    cos_radius = cos_radius.min(dot(p, centroid).clamp(-1.0, 1.0));
                }
            }
            out.push(Group { radiance: m, solid_angle: o, centroid, radius: 1.05 * cos_radius.acos() });
        }
    }
    out
}

/// A group's compensated radiance: what is above `kappa` of its radiance `radiance` (`kappa` times the
/// group's solid angle), and nothing where it is below. Clamped per group (a few patches), not per
/// cell: a light smaller than a cell keeps its weight among dim neighbours that would otherwise cancel
/// it, as Mitsuba's `mis_compensation` clamps per texel (docs/PRODUCT.md, "Compensation clamped per
/// group").
#[inline]
fn compensated(radiance: f64, kappa: f64) -> f64 {
    (radiance - kappa).max(0.0)
}

/// Share of the upper bound in a bin's lobe ([`BinLobe::weight`]): it keeps `cos / lobe` below
/// `1 / LOBE_BOUND_SHARE` times the bound's. Measured (docs/PRODUCT.md): 0.1 and 0.25 beat the bound
/// alone (1) by 1-9 % in relMSE on every shipped and held-out scene but the sun maps (equal).
pub const LOBE_BOUND_SHARE: f64 = 0.25;
/// Half-width of the smoothed cosine in [`BinLobe::weight`], in units of the widening (bin and group
/// radius). Measured: 0.4, 0.7 and 1 within 1 % of each other.
pub const LOBE_SMOOTHING: f64 = 0.7;

/// The largest glossy sharpness (a lobe of about 0.3 degrees): narrower lobes gain nothing over the
/// cells' size.
pub const MAX_SHARPNESS: f64 = 1e5;

/// The function of the angle `t` between a bin's axis and a direction that a bin's lobe follows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LobeShape {
    /// `max(0, cos t)`: a diffuse surface's cosine around its normal.
    Cosine,
    /// `1 / (1 + sharpness (1 - cos t))^2`: a glossy BSDF's lobe around its reflection direction,
    /// the shape of the GGX distribution of roughness `alpha` in the reflected angle (`t` about
    /// twice the half-vector's angle) for `sharpness = 1 / (2 alpha^2)`, tails included: a
    /// Gaussian-like lobe starves the bright light that GGX's tails reach.
    Glossy { sharpness: f64 },
}

/// The lobe of one normal bin (centre `n_b`, angular radius `delta`), or 1 for the "no normal" bin.
#[derive(Clone, Copy, Debug)]
pub struct BinLobe {
    pub centre: [f64; 3],
    /// The bin's angular radius around `centre`.
    pub delta: f64,
    pub constant: bool,
    pub shape: LobeShape,
}

impl BinLobe {
    /// The lobe of bin `b` of a cube map with `bins x bins` cells per face.
    pub fn of(b: usize, bins: usize) -> Self {
        if b >= 6 * bins * bins {
            return Self { centre: [0.0; 3], delta: 0.0, constant: true, shape: LobeShape::Cosine };
        }
        let face = b / (bins * bins);
        let (a, c) = ((b / bins) % bins, b % bins);
        let at = |s: f64, t: f64| face_direction(face, s, t);
        let edge = |k: usize| -1.0 + 2.0 * k as f64 / bins as f64;
        let centre = at(edge(a) + 1.0 / bins as f64, edge(c) + 1.0 / bins as f64);
        // The bin's angular radius: its farthest corner (the cube cell maps to a convex spherical
        // quadrilateral), widened by a hair for rounding.
        let cos_delta = [(a, c), (a + 1, c), (a, c + 1), (a + 1, c + 1)]
            .iter()
            .map(|&(i, k)| dot(centre, at(edge(i), edge(k))))
            .fold(1.0f64, f64::min)
            .clamp(-1.0, 1.0);
        Self { centre, delta: cos_delta.acos() + 1e-6, constant: false, shape: LobeShape::Cosine }
    }

    /// The same bin with lobe `shape`.
    pub fn with_shape(self, shape: LobeShape) -> Self {
        Self { shape, ..self }
    }

    /// The smallest upper bound of the clamped cosine `max(0, n.w')` over the bin's normals `n` and
    /// the directions `w'` within `radius` of the unit direction `w`: `cos(max(0, angle - delta -
    /// radius))`, zero past `pi/2 + delta + radius`.
    #[inline]
    pub fn upper_bound(&self, w: [f64; 3], radius: f64) -> f64 {
        if self.constant {
            return 1.0;
        }
        let angle = dot(self.centre, w).clamp(-1.0, 1.0).acos() - self.delta - radius;
        let cos = if angle <= 0.0 { 1.0 } else { angle.cos() };
        self.of_cos(cos)
    }

    /// The shape's value at an angle of cosine `cos`.
    #[inline]
    fn of_cos(&self, cos: f64) -> f64 {
        match self.shape {
            LobeShape::Cosine => cos.max(0.0),
            LobeShape::Glossy { sharpness } => glossy_lobe(sharpness, cos),
        }
    }

    /// A glossy lobe of `sharpness` smoothed over `+-s`: the lobe whose squared width is the sum of
    /// the two (`1 / k_s = 1 / k + s^2`).
    #[inline]
    fn glossy_smoothed(sharpness: f64, cos: f64, s: f64) -> f64 {
        glossy_lobe(sharpness / (1.0 + sharpness * s * s), cos)
    }

    /// The weight a cell's group at `w` (of angular `radius`) gets: `LOBE_BOUND_SHARE` of the upper
    /// bound plus the rest of the clamped cosine of the centre smoothed over `+-s`, `s =
    /// LOBE_SMOOTHING (delta + radius)`: an estimate of the bin's mean cosine, which the bound alone
    /// overstates near the horizon (samples spent below it), kept at least `LOBE_BOUND_SHARE` times
    /// the bound so that no direction in front of any normal of the bin is starved. Zero past
    /// `pi/2 + delta + radius`, as the bound.
    #[inline]
    pub fn weight(&self, w: [f64; 3], radius: f64) -> f64 {
        if self.constant {
            return 1.0;
        }
        let angle = dot(self.centre, w).clamp(-1.0, 1.0).acos();
        let s = LOBE_SMOOTHING * (self.delta + radius);
        if let LobeShape::Glossy { sharpness } = self.shape {
            let smoothed = Self::glossy_smoothed(sharpness, angle.cos(), s);
            return (1.0 - LOBE_BOUND_SHARE) * smoothed + LOBE_BOUND_SHARE * self.upper_bound(w, radius);
        }
        let smoothed = if angle - s >= FRAC_PI_2 {
            0.0
        } else if s > 0.0 {
            // The mean of max(0, cos t) over t in [angle - s, angle + s].
            ((angle + s).min(FRAC_PI_2).sin() - (angle - s).sin()) / (2.0 * s)
        } else {
            angle.cos().max(0.0)
        };
        (1.0 - LOBE_BOUND_SHARE) * smoothed + LOBE_BOUND_SHARE * self.upper_bound(w, radius)
    }

    /// [`Self::weight`] from angle sums instead of `acos`, `sin` and `cos`: `cos_a` is the cosine of
    /// the angle between the centre and the group's direction, `widen` the bin's `delta` plus the
    /// group's radius, `smooth` `LOBE_SMOOTHING` times that (each with its cosine and sine). Equal to
    /// `weight` to rounding (tested).
    #[inline]
    pub fn weight_from(&self, cos_a: f64, widen: Angle, smooth: Angle) -> f64 {
        if self.constant {
            return 1.0;
        }
        let ca = cos_a.clamp(-1.0, 1.0);
        let sa = ((1.0 - ca) * (1.0 + ca)).max(0.0).sqrt();
        if let LobeShape::Glossy { sharpness } = self.shape {
            let bound_cos = if widen.rad >= PI || ca >= widen.cos { 1.0 } else { ca * widen.cos + sa * widen.sin };
            let smoothed = Self::glossy_smoothed(sharpness, ca, smooth.rad);
            return (1.0 - LOBE_BOUND_SHARE) * smoothed + LOBE_BOUND_SHARE * self.of_cos(bound_cos);
        }
        // The angle a is in [0, pi]: each comparison of angles is one of the cosines and sines of
        // their sums and differences.
        let s = smooth;
        // cos and sin of a - s and a + s: a - s is in (-pi, pi], a + s in [0, 2 pi).
        let (c_minus, s_minus) = (ca * s.cos + sa * s.sin, sa * s.cos - ca * s.sin);
        let (c_plus, s_plus) = (ca * s.cos - sa * s.sin, sa * s.cos + ca * s.sin);
        let smoothed = if c_minus <= 0.0 && s_minus > 0.0 {
            0.0 // a - s >= pi/2
        } else if s.rad > 0.0 {
            let below_top = c_plus > 0.0 && s_plus >= 0.0; // a + s < pi/2
            ((if below_top { s_plus } else { 1.0 }) - s_minus) / (2.0 * s.rad)
        } else {
            ca.max(0.0)
        };
        let bound = if widen.rad >= PI || ca >= widen.cos { 1.0 } else { (ca * widen.cos + sa * widen.sin).max(0.0) };
        (1.0 - LOBE_BOUND_SHARE) * smoothed + LOBE_BOUND_SHARE * bound
    }
}

/// The glossy lobe's value ([`LobeShape::Glossy`]) at an angle of cosine `cos`.
#[inline]
fn glossy_lobe(sharpness: f64, cos: f64) -> f64 {
    let x = 1.0 + sharpness * (1.0 - cos);
    1.0 / (x * x)
}

/// Unit vector of face `face` (`2 axis + negative`) at face coordinates `(s, t)` in `[-1, 1]^2`: the
/// major axis is `axis`, `s` and `t` run along axes `axis + 1` and `axis + 2` (mod 3).
fn face_direction(face: usize, s: f64, t: f64) -> [f64; 3] {
    let axis = face / 2;
    let mut v = [0.0; 3];
    v[axis] = if face % 2 == 0 { 1.0 } else { -1.0 };
    v[(axis + 1) % 3] = s;
    v[(axis + 2) % 3] = t;
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / l, v[1] / l, v[2] / l]
}

/// The bin of a normal (map frame): its cube-map cell, or `6 bins^2` for a zero normal. The major
/// axis is the first of the largest absolute components.
#[inline]
pub fn bin_of(n: [f64; 3], bins: usize) -> usize {
    let a = [n[0].abs(), n[1].abs(), n[2].abs()];
    if !(a[0] > 0.0 || a[1] > 0.0 || a[2] > 0.0) {
        return 6 * bins * bins;
    }
    let axis = if a[0] >= a[1] && a[0] >= a[2] { 0 } else if a[1] >= a[2] { 1 } else { 2 };
    let face = 2 * axis + (n[axis] < 0.0) as usize;
    let cell = |x: f64| (((x / a[axis] + 1.0) * 0.5 * bins as f64).max(0.0) as usize).min(bins - 1);
    (face * bins + cell(n[(axis + 1) % 3])) * bins + cell(n[(axis + 2) % 3])
}

/// Probabilities of the cells of `rect = (r0, r1, c0, c1)` (of a grid `cols` wide) by the seed's rules,
/// given the rectangle's `mass`, added into `out`.
fn kd_masses(weights: &[f64], solid_angle: &[f64], cols: usize, rect: (usize, usize, usize, usize), mass: f64, eps: f64, out: &mut [f64]) {
    let (r0, r1, c0, c1) = rect;
    if r1 - r0 == 1 && c1 - c0 == 1 {
        out[r0 * cols + c0] += mass;
        return;
    }
    let sum = |f: &[f64], (a0, a1, b0, b1): (usize, usize, usize, usize)| -> f64 { (a0..a1).map(|r| f[r * cols + b0..r * cols + b1].iter().sum::<f64>()).sum() };
    let (first, second) = if r1 - r0 >= c1 - c0 {
        let m = (r0 + r1) / 2;
        ((r0, m, c0, c1), (m, r1, c0, c1))
    } else {
        let m = (c0 + c1) / 2;
        ((r0, r1, c0, m), (r0, r1, m, c1))
    };
    let (wa, wb) = (sum(weights, first), sum(weights, second));
    let node = wa + wb;
    if !(node > TAU * (wa.abs() + wb.abs())) {
        // Stopped: uniform in solid angle below.
        let total = sum(solid_angle, rect);
        for r in r0..r1 {
            for c in c0..c1 {
                out[r * cols + c] += if total > 0.0 { mass * solid_angle[r * cols + c] / total } else { mass / ((r1 - r0) * (c1 - c0)) as f64 };
            }
        }
        return;
    }
    let p = (wa / node).clamp(eps, 1.0 - eps);
    kd_masses(weights, solid_angle, cols, first, mass * p, eps, out);
    kd_masses(weights, solid_angle, cols, second, mass * (1.0 - p), eps, out);
}

/// Vose's alias table of the non-negative `masses` (not all zero): thresholds `q` and aliases. A slot of
/// mass 0 gets threshold 0 and the heaviest slot as alias, so it is never the result.
pub fn alias_table(masses: &[f64]) -> (Vec<f64>, Vec<u32>) {
    let n = masses.len();
    let total: f64 = masses.iter().sum();
    let heaviest = masses.iter().enumerate().fold(0, |b, (k, &m)| if m > masses[b] { k } else { b }) as u32;
    let mut q: Vec<f64> = masses.iter().map(|m| m * n as f64 / total).collect();
    let mut alias: Vec<u32> = (0..n as u32).collect();
    let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..n).partition(|&k| q[k] < 1.0);
    while let (Some(&s), Some(&l)) = (small.last(), large.last()) {
        small.pop();
        alias[s] = l as u32;
        q[l] -= 1.0 - q[s];
        if q[l] < 1.0 {
            large.pop();
            small.push(l);
        }
    }
    // What rounding leaves over is whole; an empty slot (never left over but by rounding) is never hit.
    for k in large.into_iter().chain(small) {
        if masses[k] > 0.0 {
            q[k] = 1.0;
        } else {
            (q[k], alias[k]) = (0.0, heaviest);
        }
    }
    (q, alias)
}

/// Spacing of Mitsuba's float32 samples (`PCG32::next_float32`: multiples of `2^-23`).
pub const SAMPLE_LATTICE: f64 = 1.0 / (1u64 << 23) as f64;

/// An alias table whose thresholds are multiples of the spacing of `u`'s fraction within a slot
/// (`len x SAMPLE_LATTICE`), at least one step for every slot of positive mass: the probabilities it
/// realises ([`alias_probabilities`]) are then exactly those a float32 sample on Mitsuba's lattice
/// realises. Without this, a slot of probability below a step (cells the seed's clamps keep alive,
/// `eps` times a parent's mass) would be drawn up to a step's worth more often than its reported
/// density says: a bias where such cells are lit.
pub fn lattice_alias_table(masses: &[f64]) -> (Vec<f64>, Vec<u32>) {
    let (mut q, alias) = alias_table(masses);
    let step = (masses.len() as f64 * SAMPLE_LATTICE).min(1.0);
    for (k, t) in q.iter_mut().enumerate() {
        if masses[k] > 0.0 && *t < 1.0 {
            *t = ((*t / step).round() * step).clamp(step, 1.0);
        }
    }
    (q, alias)
}

/// The probability of each slot under an alias table: its own share plus what the slots aliasing it
/// leave over.
pub fn alias_probabilities(q: &[f64], alias: &[u32]) -> Vec<f64> {
    let n = q.len() as f64;
    let mut p: Vec<f64> = q.iter().map(|t| t / n).collect();
    for (k, &a) in alias.iter().enumerate() {
        p[a as usize] += (1.0 - q[k]) / n;
    }
    p
}

/// The slot chosen by `u` in an alias table, and `u`'s unused fraction rescaled to `[0, 1)`.
#[inline]
pub fn alias_pick(q: &[f64], alias: &[u32], u: f64) -> (usize, f64) {
    let x = u.clamp(0.0, ONE_MINUS_EPS) * q.len() as f64;
    let k = (x as usize).min(q.len() - 1);
    let r = x - k as f64;
    if r < q[k] {
        (k, (r / q[k]).min(ONE_MINUS_EPS))
    } else {
        (alias[k] as usize, ((r - q[k]) / (1.0 - q[k])).min(ONE_MINUS_EPS))
    }
}

/// Inverse CDF on `[0, 1]` of the density proportional to `a (1 - x) + b x` (`a, b >= 0`): the
/// cancellation-free root `u (a + b) / (a + sqrt(a^2 + u (b^2 - a^2)))`.
#[inline]
pub fn sample_linear(a: f64, b: f64, u: f64) -> f64 {
    let den = a + (a * a + u * (b * b - a * a)).max(0.0).sqrt();
    if den > 0.0 { (u * (a + b) / den).clamp(0.0, 1.0) } else { u }
}

/// A point of the unit square with density proportional to `bilinear(c, x, y)`.
#[inline]
pub fn sample_bilinear(c: &[f64; 4], ux: f64, uy: f64) -> (f64, f64) {
    let x = sample_linear(c[0] + c[2], c[1] + c[3], ux);
    let y = sample_linear(c[0] + (c[1] - c[0]) * x, c[2] + (c[3] - c[2]) * x, uy);
    (x, y)
}

/// `bilinear(c, fx, fy) / sin(theta)` in patch row `r` of `pr` (rows at `theta = pi i / pr`): in the
/// two polar rows the pole's corners are 0 and the quotient is taken in the form `x / sin(x)`, which
/// stays finite (and exact) at the pole itself.
#[inline]
pub fn over_sine(c: &[f64; 4], fx: f64, fy: f64, r: usize, pr: usize) -> f64 {
    let h = PI / pr as f64;
    if r == 0 {
        (c[2] + (c[3] - c[2]) * fx) / h * x_over_sin(h * fy)
    } else if r + 1 == pr {
        (c[0] + (c[1] - c[0]) * fx) / h * x_over_sin(h * (1.0 - fy))
    } else {
        bilinear(c, fx, fy) / (h * (r as f64 + fy)).sin()
    }
}

/// `x / sin(x)` for `x` in `[0, pi/2]`, 1 at 0.
#[inline]
fn x_over_sin(x: f64) -> f64 {
    if x < 1e-4 { 1.0 + x * x / 6.0 } else { x / x.sin() }
}

/// `c = (v00, v10, v01, v11)` interpolated at `(x, y)`.
#[inline]
pub fn bilinear(c: &[f64; 4], x: f64, y: f64) -> f64 {
    let bottom = c[0] + (c[1] - c[0]) * x;
    let top = c[2] + (c[3] - c[2]) * x;
    bottom + (top - bottom) * y
}

/// Mitsuba `envmap`'s direction of lat-long coordinates.
#[inline]
pub fn direction_of_uv(u: f64, v: f64) -> [f64; 3] {
    let (st, ct) = (PI * v).sin_cos();
    let (sp, cp) = (2.0 * PI * u).sin_cos();
    [sp * st, ct, -cp * st]
}

/// Mitsuba `envmap`'s lat-long coordinates of a unit direction, `u` in `[0, 1)`.
#[inline]
pub fn uv_of(d: [f64; 3]) -> (f64, f64) {
    let u = d[0].atan2(-d[2]) * (0.5 / PI);
    let u = if u < 0.0 { u + 1.0 } else { u };
    (if u >= 1.0 { 0.0 } else { u }, d[1].clamp(-1.0, 1.0).acos() / PI)
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Where a cell's cone lies behind a bin's lobe, every group of the cell gets a weight of exactly 0
    /// (so the build may pass the cell over), and cones are found behind often enough to matter.
    #[test]
    fn cells_passed_over_have_zero_weight_in_every_group() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let unit = |v: [f64; 3]| {
            let n = dot(v, v).sqrt();
            v.map(|x| x / n)
        };
        let (mut behind, mut total) = (0usize, 0usize);
        for _ in 0..400 {
            let axis = unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]);
            let spread = rng.gen_range(0.0..0.15);
            let groups: Vec<Group> = (0..rng.gen_range(1..17))
                .map(|_| Group {
                    radiance: rng.gen_range(0.0..10.0),
                    solid_angle: 1e-3,
                    centroid: unit(axis.map(|a| a + spread * rng.gen_range(-1.0..1.0))),
                    radius: rng.gen_range(0.0..0.1),
                })
                .collect();
            let cone = CellCone::of(&groups);
            for b in 0..6 * 9 * 9 {
                let lobe = BinLobe::of(b, 9);
                let (delta, delta_s) = (Angle::of(lobe.delta), Angle::of(LOBE_SMOOTHING * lobe.delta));
                total += 1;
                if !cone.behind(lobe.centre, delta) {
                    continue;
                }
                behind += 1;
                for g in &groups {
                    let (r, r_s) = (Angle::of(g.radius), Angle::of(LOBE_SMOOTHING * g.radius));
                    let w = lobe.weight_from(dot(lobe.centre, g.centroid), delta.plus(r), delta_s.plus(r_s));
                    assert!(w == 0.0 && w.is_sign_positive(), "bin {b}: weight {w:e} in a cell passed over");
                }
            }
        }
        assert!(behind * 4 > total, "only {behind} of {total} (bin, cell) pairs passed over");
    }

    fn test_map(h: usize, w: usize) -> Vec<f64> {
        // A dim sky, a bright disc near (row h/3, column w/4) and a dark band.
        (0..h * w)
            .map(|k| {
                let (r, c) = ((k / w) as f64, (k % w) as f64);
                let sun = ((r - h as f64 / 3.0).powi(2) + (c - w as f64 / 4.0).powi(2)) < 4.0;
                if sun { 500.0 } else if (r as usize) > h * 3 / 4 { 0.0 } else { 1.0 + 0.5 * (c / w as f64) }
            })
            .collect()
    }

    fn unit(v: [f64; 3]) -> [f64; 3] {
        let l = dot(v, v).sqrt();
        [v[0] / l, v[1] / l, v[2] / l]
    }

    /// Midpoint quadrature of `f` over the sphere in `(theta, phi)` (the `1 / sin theta` of a polar
    /// patch's density cancels against the measure).
    fn integral(f: impl Fn([f64; 3]) -> f64, n: usize) -> f64 {
        let mut s = 0.0;
        for a in 0..n {
            let theta = (a as f64 + 0.5) * PI / n as f64;
            for b in 0..2 * n {
                let phi = (b as f64 + 0.5) * PI / n as f64;
                s += f([theta.sin() * phi.cos(), theta.cos(), theta.sin() * phi.sin()]) * theta.sin();
            }
        }
        s * (PI / n as f64) * (PI / n as f64)
    }

    /// `int pdf dw` patch by patch in `(u, v)` (`dw = 2 pi^2 sin(theta) du dv`), with the 2 x 2 Gauss
    /// rule, exact for the bilinear `pdf sin(theta)` inside a patch: the density found by direction
    /// (`pdf`) integrates to 1 if it reads the tables the way `sample` writes them.
    fn patch_integral(warp: &ProductWarp, n: [f64; 3]) -> f64 {
        let (rows, cols) = warp.grid();
        let g = [0.5 - 0.5 / 3f64.sqrt(), 0.5 + 0.5 / 3f64.sqrt()];
        let mut s = 0.0;
        for r in 0..rows - 1 {
            for j in 0..cols {
                for fy in g {
                    for fx in g {
                        let u = ((j as f64 + 0.5 + fx) / cols as f64).fract();
                        let v = (r as f64 + fy) / (rows - 1) as f64;
                        let d = direction_of_uv(u, v);
                        s += warp.pdf(n, d) * (PI * v).sin() * 0.25;
                    }
                }
            }
        }
        s * 2.0 * PI * PI / ((rows - 1) * cols) as f64
    }

    #[test]
    fn pdf_integrates_to_one_and_matches_sampling() {
        let (h, w) = (32, 64);
        let lum = test_map(h, w);
        for &(bins, rows, eps, comp) in &[(3, 8, 0.01, 0.0), (5, 4, 0.1, 0.5), (1, 16, 0.001, 0.9)] {
            let warp = ProductWarp::new(&lum, h, w, bins, rows, eps, comp).unwrap();
            for n in [unit([0.3, 0.8, -0.2]), unit([0.0, -1.0, 0.05]), [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]] {
                let total = patch_integral(&warp, n);
                assert!((total - 1.0).abs() < 1e-12, "bins {bins}, n {n:?}: {total}");
                let mut seed = 12345u64;
                for _ in 0..2000 {
                    let mut next = || {
                        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        (seed >> 11) as f64 / (1u64 << 53) as f64
                    };
                    let u = [next(), next()];
                    let (d, p) = warp.sample(n, u);
                    assert!((dot(d, d) - 1.0).abs() < 1e-12);
                    assert!(p > 0.0 && p.is_finite());
                    assert_eq!(p, warp.pdf(n, d));
                }
            }
        }
    }

    #[test]
    fn lobe_bounds_a_share_of_the_cosine_over_its_bin_and_vanishes_behind_it() {
        let bins = 5;
        let mut seed = 7u64;
        let mut next = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let mut behind = 0;
        for _ in 0..20000 {
            let n = unit([next(), next(), next()]);
            let w = unit([next(), next(), next()]);
            let lobe = BinLobe::of(bin_of(n, bins), bins);
            let cos = dot(n, w).max(0.0);
            assert!(lobe.upper_bound(w, 0.0) + 1e-12 >= cos, "n {n:?} w {w:?}");
            assert!(lobe.weight(w, 0.0) + 1e-12 >= LOBE_BOUND_SHARE * cos, "n {n:?} w {w:?}");
            assert!(lobe.weight(w, 0.0) <= lobe.upper_bound(w, 0.0) + 1e-12);
            if dot(lobe.centre, w) < -lobe.delta.sin() {
                assert_eq!(lobe.weight(w, 0.0), 0.0, "n {n:?} w {w:?}");
                behind += 1;
            }
        }
        assert!(behind > 5000);
    }

    /// A glossy bin's lobe keeps a share of the glossy lobe of every axis in the bin.
    #[test]
    fn glossy_lobe_bounds_a_share_of_every_axis_lobe_in_its_bin() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for sharpness in [1.0, 30.0, 2000.0] {
            let shape = LobeShape::Glossy { sharpness };
            for _ in 0..20000 {
                let r = unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]);
                let w = unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]);
                let lobe = BinLobe::of(bin_of(r, 7), 7).with_shape(shape);
                let g = glossy_lobe(sharpness, dot(r, w));
                assert!(lobe.upper_bound(w, 0.0) * (1.0 + 1e-12) >= g, "r {r:?} w {w:?}");
                assert!(lobe.weight(w, 0.0) * (1.0 + 1e-12) >= LOBE_BOUND_SHARE * g);
                // The smoothed part has heavier tails than the bound: a weight above it is allowed.
                assert!(lobe.weight(w, 0.0) <= 1.0);
            }
        }
        let err = |r: Result<ProductWarp>| r.err().map(|e| e.to_string()).unwrap_or_default();
        let lum = vec![1.0; 8 * 16];
        for bad in [0.0, -1.0, f64::NAN, 2e5] {
            assert!(err(ProductWarp::with_lobe(&lum, 8, 16, 3, 4, 0.01, 0.0, LobeShape::Glossy { sharpness: bad })).contains("lobe_sharpness"));
        }
    }

    /// The build's trigonometry-free lobe is `BinLobe::weight` to rounding, at every angle, for bins of
    /// every size and groups from points to hemispheres.
    #[test]
    fn lobe_from_angle_sums_is_the_lobe() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(31);
        let mut worst: f64 = 0.0;
        let shapes = [LobeShape::Cosine, LobeShape::Glossy { sharpness: 2.0 }, LobeShape::Glossy { sharpness: 300.0 }];
        for (bins, shape) in [1usize, 2, 9, 32].into_iter().flat_map(|b| shapes.map(|s| (b, s))) {
            for b in (0..6 * bins * bins).step_by((bins * bins / 4).max(1)) {
                let lobe = BinLobe::of(b, bins).with_shape(shape);
                for _ in 0..2000 {
                    let w = unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]);
                    let radius = [0.0, 1e-3, 0.05, 0.4, 1.5][rng.gen_range(0..5)];
                    let fast = lobe.weight_from(dot(lobe.centre, w), Angle::of(lobe.delta).plus(Angle::of(radius)),
                        Angle::of(LOBE_SMOOTHING * lobe.delta).plus(Angle::of(LOBE_SMOOTHING * radius)));
                    worst = worst.max((fast - lobe.weight(w, radius)).abs());
                }
            }
        }
        assert!(worst < 1e-12, "{worst:e}");
    }

    #[test]
    fn alias_tables_reproduce_their_masses() {
        let masses = [0.0, 3.0, 1.0, 0.0, 0.5, 2.5, 0.0, 1.0];
        let (q, alias) = alias_table(&masses);
        let mut got = [0.0; 8];
        for k in 0..8 {
            got[k] += q[k] / 8.0;
            got[alias[k] as usize] += (1.0 - q[k]) / 8.0;
        }
        for k in 0..8 {
            assert!((got[k] - masses[k] / 8.0).abs() < 1e-15, "{got:?}");
        }
    }

    #[test]
    fn bilinear_sampling_inverts_its_cdf() {
        let c = [0.0, 2.0, 1.0, 5.0];
        for k in 0..100 {
            let ux = (k as f64 + 0.5) / 100.0;
            let (x, _) = sample_bilinear(&c, ux, 0.5);
            // Marginal CDF of (1-x)(c0+c2) + x(c1+c3), normalised.
            let (a, b) = (c[0] + c[2], c[1] + c[3]);
            let cdf = (a * x + 0.5 * (b - a) * x * x) / (0.5 * (a + b));
            assert!((cdf - ux).abs() < 1e-12);
        }
    }

    #[test]
    fn compensation_lowers_dim_cells_and_keeps_them_positive() {
        let (h, w) = (32, 64);
        let lum = test_map(h, w);
        let plain = ProductWarp::new(&lum, h, w, 3, 8, 0.01, 0.0).unwrap();
        let comp = ProductWarp::new(&lum, h, w, 3, 8, 0.01, 0.9).unwrap();
        let n = [0.0, 1.0, 0.0];
        let sky = direction_of_uv(0.75, 0.3);
        assert!(comp.pdf(n, sky) < plain.pdf(n, sky));
        assert!(comp.pdf(n, sky) > 0.0);
    }

    /// A light smaller than a cell, among dim texels that compensation pushes below zero, keeps its
    /// compensated weight: compensation is clamped per group, so the dim neighbours do not cancel it
    /// (with the weight summed signed over the cell, the cell goes negative and the light gets only
    /// the clamps' share).
    #[test]
    fn compensation_keeps_a_light_smaller_than_a_cell() {
        let (h, w) = (32, 64);
        let mut lum = vec![1.0; h * w];
        lum[..6 * w].fill(8.0); // a bright band around the pole raises the lobe's mean radiance
        let (i, j) = (12, 20);
        lum[i * w + j] = 25.0; // a one-texel light in a cell of 4 x 4 patches of 1.0
        let spot = direction_of_uv((j as f64 + 0.5) / w as f64, i as f64 / (h - 1) as f64);
        let band = direction_of_uv(0.3, 0.05);
        let n = spot;
        let plain = ProductWarp::new(&lum, h, w, 3, 8, 0.01, 0.0).unwrap();
        let comp = ProductWarp::new(&lum, h, w, 3, 8, 0.01, 0.9).unwrap();
        // Measured: 0.54x and 1.8x (summed signed per cell: 2.5e-4x and 0.03x).
        assert!(comp.pdf(n, spot) > 0.25 * plain.pdf(n, spot), "{} against {}", comp.pdf(n, spot), plain.pdf(n, spot));
        assert!(comp.pdf(n, band) > plain.pdf(n, band), "{} against {}", comp.pdf(n, band), plain.pdf(n, band));
    }

    #[test]
    fn black_and_tiny_maps_give_normalised_positive_densities() {
        for (h, w) in [(1, 1), (4, 8), (3, 5), (2, 1)] {
            for lum in [vec![0.0; h * w], vec![-2.0; h * w]] {
                let warp = ProductWarp::new(&lum, h, w, 2, 4, 0.01, 0.5).unwrap();
                let n = unit([0.1, 1.0, 0.2]);
                let total = patch_integral(&warp, n);
                assert!((total - 1.0).abs() < 1e-12, "{h}x{w}: {total}");
                let coarse = integral(|d| warp.pdf(n, d), 400);
                assert!((coarse - 1.0).abs() < 1e-2, "{h}x{w}: {coarse}");
                for u in [[0.0, 0.0], [0.5, 0.999], [0.999999, 0.3]] {
                    let (d, p) = warp.sample(n, u);
                    assert!(p > 0.0 && p.is_finite() && (dot(d, d) - 1.0).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn bad_arguments_are_named() {
        let lum = test_map(8, 16);
        let err = |r: Result<ProductWarp>| r.unwrap_err().to_string();
        assert!(err(ProductWarp::new(&lum, 8, 16, 0, 4, 0.01, 0.0)).contains("bins"));
        assert!(err(ProductWarp::new(&lum, 8, 16, 3, 0, 0.01, 0.0)).contains("cell_rows"));
        assert!(err(ProductWarp::new(&lum, 8, 16, 3, 4, 0.0, 0.0)).contains("epsilon"));
        assert!(err(ProductWarp::new(&lum, 8, 16, 3, 4, 0.01, 1.0)).contains("compensation"));
        assert!(err(ProductWarp::new(&lum[..100], 8, 16, 3, 4, 0.01, 0.0)).contains("luminance"));
        let mut bad = lum.clone();
        bad[17] = f64::NAN;
        assert!(err(ProductWarp::new(&bad, 8, 16, 3, 4, 0.01, 0.0)).contains("row 1, column 1"));
        let warp = ProductWarp::new(&lum, 8, 16, 3, 4, 0.01, 0.0).unwrap();
        assert!(err(warp.for_lobe(LobeShape::Glossy { sharpness: 0.0 })).contains("lobe_sharpness"));
        assert!(err(warp.for_lobe(LobeShape::Glossy { sharpness: f64::NAN })).contains("lobe_sharpness"));
    }

    /// A warp made for another lobe from a warp of the map is the warp built from the map for that
    /// lobe, table for table, and holds the first one's map tables.
    #[test]
    fn warps_for_other_lobes_share_the_map_and_equal_fresh_builds() {
        let (h, w) = (32, 64);
        let lum = test_map(h, w);
        let cosine = ProductWarp::new(&lum, h, w, 3, 8, 0.01, 0.5).unwrap();
        for shape in [LobeShape::Glossy { sharpness: 16.0 }, LobeShape::Glossy { sharpness: 0.5 }, LobeShape::Cosine] {
            let fresh = ProductWarp::with_lobe(&lum, h, w, 3, 8, 0.01, 0.5, shape).unwrap();
            let derived = cosine.for_lobe(shape).unwrap();
            assert!(derived.shares_map(&cosine) && !fresh.shares_map(&cosine));
            assert_eq!(derived.shape(), shape);
            assert_eq!((derived.bins(), derived.epsilon(), derived.compensation()), (3, 0.01, 0.5));
            assert_eq!((derived.grid(), derived.layout()), (fresh.grid(), fresh.layout()));
            assert_eq!(derived.cell_q(), fresh.cell_q());
            assert_eq!(derived.cell_alias(), fresh.cell_alias());
            assert_eq!(derived.cell_density(), fresh.cell_density());
            assert_eq!(derived.patch_q(), fresh.patch_q());
            assert_eq!(derived.patch_alias(), fresh.patch_alias());
            assert_eq!(derived.texels(), fresh.texels());
            let n = unit([0.3, 0.8, -0.2]);
            assert_eq!(derived.sample(n, [0.3, 0.7]), fresh.sample(n, [0.3, 0.7]));
        }
    }
}

//! The `mitsuba_plugin._core` extension module. Arrays arrive as C-contiguous float64 (the Python layer
//! in `mitsuba_plugin/core.py` converts and shapes them); every batch call releases the GIL and runs on
//! all cores; every bad argument becomes a `ValueError` naming it.

use crate::basis::{order_from_len, BasisScratch, MAX_ORDER};
use crate::error::ArgError;
use crate::kernels::{product as kernel_product, tree, Isa};
use crate::product::{bin_of, LobeShape, ProductWarp, LOBE_BOUND_SHARE, MAX_BINS, MAX_CELL_ROWS};
use crate::warp::{level_offset, Method, ShWarp, BATCH_CHUNK, EDGE_GUARD, MAX_DEPTH, NOISE_FLOOR, OFFSET_MARGIN};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

fn value_error(e: ArgError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

fn contiguous<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    name: &'static str,
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| value_error(ArgError::new(name, "array must be C-contiguous")))
}

fn check_coeffs(c: &[f64]) -> PyResult<usize> {
    let order = order_from_len(c.len()).ok_or_else(|| {
        value_error(ArgError::new("coeffs", format!("length {} is not a perfect square (order+1)**2", c.len())))
    })?;
    if order > MAX_ORDER {
        return Err(value_error(ArgError::new("coeffs", format!("order {order} exceeds the maximum {MAX_ORDER}"))));
    }
    if let Some((i, v)) = c.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(value_error(ArgError::new("coeffs", format!("coefficient {i} is {v}; all must be finite"))));
    }
    Ok(order)
}

/// Normalised copies of `n x 3` directions; zero-length or non-finite ones are an error naming how
/// many there are and the first. Directions already unit to rounding (as the warps return them) are
/// kept bit for bit, so that `pdf(sample(u).dirs)` sees exactly the direction `sample` priced.
fn unit_directions(d: &[f64]) -> PyResult<Vec<f64>> {
    let mut out = d.to_vec();
    let bad: Vec<usize> = out
        .par_chunks_mut(3)
        .enumerate()
        .filter_map(|(k, v)| {
            let n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            let m = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            if !(v.iter().all(|x| x.is_finite()) && m > 0.0) {
                return Some(k);
            }
            if !(n2 - 1.0).abs().le(&(4.0 * f64::EPSILON)) {
                normalise(v, m);
            }
            None
        })
        .collect();
    if let Some(&first) = bad.first() {
        let v = &d[3 * first..3 * first + 3];
        return Err(value_error(ArgError::new(
            "dirs",
            format!("{} direction(s) are zero-length or not finite; the first is row {first}: {v:?}", bad.len()),
        )));
    }
    Ok(out)
}

/// `v / |v|` for a finite `v` whose largest absolute component is `m > 0`, scaled by `m` first so that
/// huge and tiny vectors keep their direction (their squares would overflow or vanish).
fn normalise(v: &mut [f64], m: f64) {
    v.iter_mut().for_each(|x| *x /= m);
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.iter_mut().for_each(|x| *x /= n);
}

/// Samples must lie in [0, 1); NaN or values outside are an error naming how many and the first.
fn check_unit_square(u: &[f64]) -> PyResult<()> {
    let bad: Vec<usize> = u.par_iter().enumerate().filter(|(_, &x)| !(0.0..1.0).contains(&x)).map(|(k, _)| k).collect();
    match bad.first() {
        None => Ok(()),
        Some(&first) => Err(value_error(ArgError::new(
            "u",
            format!(
                "{} value(s) outside [0, 1) or NaN; the first is row {}, column {}: {:?}",
                bad.len(),
                first / 2,
                first % 2,
                u[first]
            ),
        ))),
    }
}

/// A lat-long map and an order as the projections take them: `(texels, height, width, order)`, or the
/// `ValueError` naming the argument.
fn map_and_order<'a>(values: &'a PyReadonlyArray2<'_, f64>, order: i64) -> PyResult<(&'a [f64], usize, usize, usize)> {
    if order < 0 || order as usize > MAX_ORDER {
        return Err(value_error(ArgError::new("order", format!("{order} is outside 0..={MAX_ORDER}"))));
    }
    let (h, w) = (values.shape()[0], values.shape()[1]);
    if h == 0 || w == 0 {
        return Err(value_error(ArgError::new("image", format!("shape ({h}, {w}) has no texels"))));
    }
    Ok((contiguous("image", values)?, h, w, order as usize))
}

#[pyfunction]
#[pyo3(signature = (values, order))]
fn project_latlong<'py>(
    py: Python<'py>,
    values: PyReadonlyArray2<'py, f64>,
    order: i64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (v, h, w, order) = map_and_order(&values, order)?;
    let c = py.allow_threads(|| crate::projection::project_latlong(v, h, w, order));
    Ok(c.into_pyarray(py))
}

#[pyfunction]
#[pyo3(signature = (values, order))]
fn band_energies<'py>(
    py: Python<'py>,
    values: PyReadonlyArray2<'py, f64>,
    order: i64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (v, h, w, order) = map_and_order(&values, order)?;
    let e = py.allow_threads(|| crate::projection::band_energies(v, h, w, order));
    Ok(e.into_pyarray(py))
}

/// The map-frame coefficients up to `order` (`projection::project_map_frame`).
#[pyfunction]
#[pyo3(signature = (values, order))]
fn project_map_frame<'py>(py: Python<'py>, values: PyReadonlyArray2<'py, f64>, order: i64) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let (v, h, w, order) = map_and_order(&values, order)?;
    Ok(py.allow_threads(|| crate::projection::project_map_frame(v, h, w, order)).into_pyarray(py))
}

/// Emitter-frame coefficients of `order` from map-frame ones (`projection::rotate_to_emitter`).
#[pyfunction]
#[pyo3(signature = (map_frame, order))]
fn rotate_map_frame<'py>(py: Python<'py>, map_frame: PyReadonlyArray1<'py, f64>, order: i64) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let c = contiguous("map_frame", &map_frame)?;
    let have = order_from_len(c.len()).ok_or_else(|| value_error(ArgError::new("map_frame", format!("length {} is not (order+1)**2", c.len()))))?;
    if order < 0 || order as usize > have {
        return Err(value_error(ArgError::new("order", format!("{order} is outside 0..={have} (the map-frame coefficients' order)"))));
    }
    Ok(py.allow_threads(|| crate::projection::rotate_to_emitter(c, order as usize)).into_pyarray(py))
}

/// The luminance (f64, Mitsuba's weights) of columns `c0..c1` of a float32 `(H, W, C >= 3)` image, in
/// one pass without a float64 copy of the image (`sh_envmap` reads envmap's tensor, halo columns
/// left out). A non-finite luminance is an error naming its texel.
#[pyfunction]
#[pyo3(signature = (image, c0, c1))]
fn rgb_luminance<'py>(py: Python<'py>, image: PyReadonlyArray3<'py, f32>, c0: usize, c1: usize) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (h, w, c) = (image.shape()[0], image.shape()[1], image.shape()[2]);
    if c < 3 || c0 > c1 || c1 > w {
        return Err(value_error(ArgError::new("image", format!("shape ({h}, {w}, {c}) has no RGB columns {c0}..{c1}"))));
    }
    let data = image.as_slice().map_err(|_| value_error(ArgError::new("image", "must be C-contiguous".to_string())))?;
    let cols = c1 - c0;
    let weights = crate::projection::LUMINANCE_WEIGHTS;
    let out: Vec<f64> = py.allow_threads(|| {
        use rayon::prelude::*;
        let mut out = vec![0.0; h * cols];
        let row_of = |(i, row): (usize, &mut [f64])| {
            for (j, o) in row.iter_mut().enumerate() {
                let t = &data[(i * w + c0 + j) * c..(i * w + c0 + j) * c + 3];
                *o = weights[0] * t[0] as f64 + weights[1] * t[1] as f64 + weights[2] * t[2] as f64;
            }
        };
        // A pass at memory speed: threads pay off only for large maps (waking them, right after a
        // Dr.Jit kernel whose workers still spin, cost more than the pass itself at 512x256).
        if h * cols >= 1 << 20 {
            out.par_chunks_mut(cols.max(1)).enumerate().for_each(row_of);
        } else {
            out.chunks_mut(cols.max(1)).enumerate().for_each(row_of);
        }
        out
    });
    if let Some(k) = out.iter().position(|v| !v.is_finite()) {
        return Err(value_error(ArgError::new("image", format!("texel (row, column) ({}, {}) has a luminance of {}; all must be finite", k / cols, k % cols, out[k]))));
    }
    let array = numpy::ndarray::Array2::from_shape_vec((h, cols), out).map_err(|e| value_error(ArgError::new("image", e.to_string())))?;
    Ok(array.into_pyarray(py))
}

/// `(m1, m2)` per candidate and normal (`candidates x normals`) of light sampling with each row of
/// `pdfs` (`candidates x points`; `moments::irradiance_moments`).
#[pyfunction]
#[pyo3(signature = (weights, radiance, cos, pdfs, mis))]
#[allow(clippy::type_complexity)]
fn irradiance_moments<'py>(
    py: Python<'py>,
    weights: PyReadonlyArray1<'py, f64>,
    radiance: PyReadonlyArray1<'py, f64>,
    cos: PyReadonlyArray2<'py, f64>,
    pdfs: PyReadonlyArray2<'py, f64>,
    mis: bool,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
    let (w, l, c, p) = (contiguous("weights", &weights)?, contiguous("radiance", &radiance)?, contiguous("cos", &cos)?, contiguous("pdfs", &pdfs)?);
    let (normals, candidates) = (cos.shape()[1], pdfs.shape()[0]);
    if l.len() != w.len() || cos.shape()[0] != w.len() {
        return Err(value_error(ArgError::new("cos", format!("{:?} does not match {} points", cos.shape(), w.len()))));
    }
    if pdfs.shape()[1] != w.len() {
        return Err(value_error(ArgError::new("pdfs", format!("{:?} does not match {} points", pdfs.shape(), w.len()))));
    }
    let (m1, m2) = py.allow_threads(|| crate::moments::irradiance_moments(w, l, c, p, normals, mis));
    let shape = |v: Vec<f64>| numpy::ndarray::Array2::from_shape_vec((candidates, normals), v).expect("candidates x normals");
    Ok((shape(m1).into_pyarray(py), shape(m2).into_pyarray(py)))
}

#[pyfunction]
fn eval_sh<'py>(
    py: Python<'py>,
    coeffs: PyReadonlyArray1<'py, f64>,
    dirs: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let c = contiguous("coeffs", &coeffs)?;
    let order = check_coeffs(c)?;
    let d = unit_directions(contiguous("dirs", &dirs)?)?;
    let out = py.allow_threads(|| {
        d.par_chunks(3)
            .map_init(|| BasisScratch::new(order), |sc, v| sc.eval_sum(c, [v[0], v[1], v[2]]))
            .collect::<Vec<f64>>()
    });
    Ok(out.into_pyarray(py))
}

#[pyfunction]
fn region_integral(coeffs: PyReadonlyArray1<'_, f64>, z0: f64, z1: f64, phi0: f64, phi1: f64) -> PyResult<f64> {
    let c = contiguous("coeffs", &coeffs)?;
    let order = check_coeffs(c)?;
    if !(-1.0 <= z0 && z0 <= z1 && z1 <= 1.0) {
        return Err(value_error(ArgError::new("z", format!("({z0}, {z1}) must satisfy -1 <= z0 <= z1 <= 1"))));
    }
    if !(phi0.is_finite() && phi1.is_finite() && phi0 <= phi1) {
        return Err(value_error(ArgError::new("phi", format!("({phi0}, {phi1}) must be finite with phi0 <= phi1"))));
    }
    Ok(crate::integrals::region_integral(c, order, (z0, z1), (phi0, phi1)))
}

/// `(min, argmin, max_abs)` of the reconstruction over the sphere.
#[pyfunction]
fn find_minimum<'py>(py: Python<'py>, coeffs: PyReadonlyArray1<'py, f64>) -> PyResult<(f64, [f64; 3], f64)> {
    let c = contiguous("coeffs", &coeffs)?;
    let order = check_coeffs(c)?;
    let e = py.allow_threads(|| crate::extrema::find_minimum(c, order));
    Ok((e.min, e.argmin, e.max_abs))
}

/// Integrals of the reconstruction over the `2^depth x 2^depth` warp leaves, `(res, res)` flattened.
#[pyfunction]
fn leaf_integrals<'py>(py: Python<'py>, coeffs: PyReadonlyArray1<'py, f64>, depth: i64) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let c = contiguous("coeffs", &coeffs)?;
    let order = check_coeffs(c)?;
    if depth < 0 || depth > MAX_DEPTH as i64 {
        return Err(value_error(ArgError::new("depth", format!("{depth} is outside 0..={MAX_DEPTH}"))));
    }
    let out = py.allow_threads(|| crate::integrals::leaf_integrals(c, order, depth as u32));
    Ok(out.into_pyarray(py))
}

/// Leaf PDFs of the robust warp with `epsilon` over `leaf_integrals(coeffs, depth)`.
#[pyfunction]
fn robust_leaf_pdf<'py>(py: Python<'py>, leaves: PyReadonlyArray1<'py, f64>, epsilon: f64) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let l = contiguous("leaves", &leaves)?.to_vec();
    let depth = crate::warp::depth_of_leaves(l.len());
    let out = py.allow_threads(|| crate::warp::robust_leaf_pdf(l, depth, epsilon)).map_err(value_error)?;
    Ok(out.into_pyarray(py))
}

/// `robust_leaf_pdf` for each of `epsilons`, read at the leaf indices `cells`: `(len(epsilons),
/// len(cells))`.
#[pyfunction]
fn robust_leaf_pdfs<'py>(
    py: Python<'py>,
    leaves: PyReadonlyArray1<'py, f64>,
    epsilons: Vec<f64>,
    cells: PyReadonlyArray1<'py, i64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let l = contiguous("leaves", &leaves)?.to_vec();
    let depth = crate::warp::depth_of_leaves(l.len());
    let c = contiguous("cells", &cells)?;
    if let Some(&bad) = c.iter().find(|&&v| v < 0) {
        return Err(value_error(ArgError::new("cells", format!("leaf index {bad} is negative"))));
    }
    let cells: Vec<usize> = c.iter().map(|&v| v as usize).collect();
    let out = py.allow_threads(|| crate::warp::robust_leaf_pdfs(l, depth, &epsilons, &cells)).map_err(value_error)?;
    Ok(numpy::ndarray::Array2::from_shape_vec((epsilons.len(), cells.len()), out).expect("candidates x cells").into_pyarray(py))
}

/// A caller's output array: float64, C-contiguous, writeable, of the given shape (checked here so
/// that the message names it; numpy's own casting rules would otherwise apply silently).
fn out_array<'py, D: numpy::ndarray::Dimension>(
    name: &'static str,
    a: Bound<'py, numpy::PyArray<f64, D>>,
    shape: &[usize],
) -> PyResult<Bound<'py, numpy::PyArray<f64, D>>> {
    if a.shape() != shape {
        return Err(value_error(ArgError::new(name, format!("has shape {:?}, expected {:?}", a.shape(), shape))));
    }
    if !a.is_c_contiguous() {
        return Err(value_error(ArgError::new(name, "must be C-contiguous")));
    }
    if a.try_readwrite().is_err() {
        return Err(value_error(ArgError::new(name, "is not writeable, or is borrowed elsewhere")));
    }
    Ok(a)
}

/// A batch sample's outputs: directions `(n, 3)` and PDFs `(n,)`.
type SampleArrays<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>);

/// The batch calls' outputs: the caller's `out` (checked, named `out[0]`, `out[1]`) or fresh arrays
/// of `n` directions and `n` PDFs.
fn sample_outputs<'py>(py: Python<'py>, out: Option<SampleArrays<'py>>, n: usize) -> PyResult<SampleArrays<'py>> {
    Ok(match out {
        Some((d, p)) => (out_array("out[0]", d, &[n, 3])?, out_array("out[1]", p, &[n])?),
        // SAFETY: every element is written by the batch call before the arrays reach Python.
        None => unsafe { (PyArray2::<f64>::new(py, [n, 3], false), PyArray1::<f64>::new(py, n, false)) },
    })
}

/// The caller's `out` (checked) or a fresh array of `n` PDFs.
fn pdf_output<'py>(py: Python<'py>, out: Option<Bound<'py, PyArray1<f64>>>, n: usize) -> PyResult<Bound<'py, PyArray1<f64>>> {
    Ok(match out {
        Some(o) => out_array("out", o, &[n])?,
        // SAFETY: every element is written by the batch call before the array reaches Python.
        None => unsafe { PyArray1::<f64>::new(py, n, false) },
    })
}

/// The kernels' instruction-set path in use (`portable`, `avx2`, `avx512`).
#[pyfunction]
fn kernel_isa() -> &'static str {
    Isa::selected().name()
}

/// The Rust warp; see `mitsuba_plugin.SHWarp` for the documented Python face.
#[pyclass(name = "SHWarp", module = "mitsuba_plugin._core", frozen)]
struct PyShWarp {
    inner: ShWarp,
    order: usize,
}

#[pymethods]
impl PyShWarp {
    #[new]
    #[pyo3(signature = (coeffs, depth, epsilon, method))]
    fn new(py: Python<'_>, coeffs: PyReadonlyArray1<'_, f64>, depth: i64, epsilon: f64, method: &str) -> PyResult<Self> {
        let c = contiguous("coeffs", &coeffs)?;
        let order = check_coeffs(c)?;
        let method = Method::parse(method).map_err(value_error)?;
        if depth < 0 || depth > MAX_DEPTH as i64 {
            return Err(value_error(ArgError::new("depth", format!("{depth} is outside 0..={MAX_DEPTH}"))));
        }
        let inner = py.allow_threads(|| ShWarp::new(c, depth as u32, epsilon, method)).map_err(value_error)?;
        Ok(Self { inner, order })
    }

    /// The robust warp of `coeffs` from their leaf integrals at `depth` computed before
    /// (`leaf_integrals(coeffs, depth)`), so that they are not computed twice (`sh_envmap`'s load).
    #[staticmethod]
    #[pyo3(signature = (coeffs, leaves, depth, epsilon))]
    fn robust_from_leaves(py: Python<'_>, coeffs: PyReadonlyArray1<'_, f64>, leaves: PyReadonlyArray1<'_, f64>, depth: i64, epsilon: f64) -> PyResult<Self> {
        let order = check_coeffs(contiguous("coeffs", &coeffs)?)?;
        if depth < 0 || depth > MAX_DEPTH as i64 {
            return Err(value_error(ArgError::new("depth", format!("{depth} is outside 0..={MAX_DEPTH}"))));
        }
        let l = contiguous("leaves", &leaves)?.to_vec();
        let inner = py.allow_threads(|| ShWarp::robust_from_leaves(l, depth as u32, epsilon)).map_err(value_error)?;
        Ok(Self { inner, order })
    }

    /// One parallel pass of the batch kernels: each chunk checks its `u` and samples it, writing
    /// straight into the numpy outputs (fresh ones, or the caller's `out`); only when some `u` is bad
    /// does a second pass find the first for the message.
    #[pyo3(signature = (u, out=None, reference=false))]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        u: PyReadonlyArray2<'py, f64>,
        out: Option<SampleArrays<'py>>,
        reference: bool,
    ) -> PyResult<SampleArrays<'py>> {
        let u = contiguous("u", &u)?;
        let n = u.len() / 2;
        let (dirs, pdf) = sample_outputs(py, out, n)?;
        {
            let mut dw = dirs.readwrite();
            let mut pw = pdf.readwrite();
            let (d, p) = (dw.as_slice_mut().expect("contiguous"), pw.as_slice_mut().expect("contiguous"));
            let isa = Isa::selected();
            let ok = py.allow_threads(|| {
                d.par_chunks_mut(3 * BATCH_CHUNK)
                    .zip(p.par_chunks_mut(BATCH_CHUNK))
                    .zip(u.par_chunks(2 * BATCH_CHUNK))
                    .map(|((d, p), u)| {
                        let ok = u.iter().all(|x| (0.0..1.0).contains(x));
                        if ok && reference {
                            self.inner.sample_chunk(u, d, p);
                        } else if ok {
                            tree::sample_chunk(&self.inner, isa, u, d, p);
                        }
                        ok
                    })
                    .reduce(|| true, |a, b| a && b)
            });
            if !ok {
                check_unit_square(u)?;
            }
        }
        Ok((dirs, pdf))
    }

    /// Leaf indices `(i, j)` and positions `(fz, fphi)` inside them, as `(n, 4)` float64 rows.
    fn sample_leaf<'py>(&self, py: Python<'py>, u: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let u = contiguous("u", &u)?;
        check_unit_square(u)?;
        let out: Vec<f64> = py.allow_threads(|| {
            u.par_chunks(2)
                .flat_map_iter(|v| {
                    let (i, j, fz, fp) = self.inner.sample_leaf([v[0], v[1]]);
                    [i as f64, j as f64, fz, fp]
                })
                .collect()
        });
        Ok(out.into_pyarray(py))
    }

    /// One parallel pass of the batch kernels: each direction is checked, normalised as
    /// `unit_directions` does (`v / |v|`) and looked up, into the numpy output (fresh, or the caller's
    /// `out`); only when some direction is bad does `unit_directions` run, for the message.
    #[pyo3(signature = (dirs, out=None))]
    fn pdf<'py>(
        &self,
        py: Python<'py>,
        dirs: PyReadonlyArray2<'py, f64>,
        out: Option<Bound<'py, PyArray1<f64>>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let d = contiguous("dirs", &dirs)?;
        let n = d.len() / 3;
        let out = pdf_output(py, out, n)?;
        {
            let mut ow = out.readwrite();
            let o = ow.as_slice_mut().expect("contiguous");
            let isa = Isa::selected();
            let ok = py.allow_threads(|| tree::pdf_batch(&self.inner, isa, d, o));
            if !ok {
                // A bad row (named here), or rows whose squared length leaves f64's range: those
                // are normalised by their largest component first, and the batch runs again.
                let unit = unit_directions(d)?;
                py.allow_threads(|| tree::pdf_batch(&self.inner, isa, &unit, o));
            }
        }
        Ok(out)
    }

    /// Whether the batch kernels walk this warp in f32 (false: its splits are too close to 0 or 1,
    /// and they run the f64 reference).
    #[getter]
    fn kernel(&self) -> bool {
        self.inner.kernel_nodes().is_some()
    }

    /// The `u` that `sample` maps to each direction.
    fn invert<'py>(&self, py: Python<'py>, dirs: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let d = unit_directions(contiguous("dirs", &dirs)?)?;
        let out: Vec<f64> = py.allow_threads(|| {
            d.par_chunks(3).flat_map_iter(|v| self.inner.invert([v[0], v[1], v[2]])).collect()
        });
        Ok(out.into_pyarray(py))
    }

    /// Flat tables of the finished warp, for Dr.Jit code: see `mitsuba_plugin.SHWarp.tables`.
    fn tables<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let k = self.inner.depth();
        d.set_item("depth", k)?;
        d.set_item("epsilon", self.inner.epsilon())?;
        d.set_item("method", self.inner.method().name())?;
        d.set_item("level_offsets", (0..=k).map(level_offset).collect::<Vec<_>>())?;
        d.set_item("split_z", self.inner.split_z().to_vec().into_pyarray(py))?;
        d.set_item("split_phi", self.inner.split_phi().to_vec().into_pyarray(py))?;
        let res = 1usize << k;
        d.set_item("leaf_pdf", self.inner.leaf_pdf().to_vec().into_pyarray(py).reshape([res, res])?)?;
        Ok(d)
    }

    /// The tables Dr.Jit reads, in float32: the splits rounded, and the leaf PDFs rounded with those
    /// positive but below float32's smallest normal raised to it (no leaf a sample can reach reports 0).
    fn tables32<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let k = self.inner.depth();
        d.set_item("level_offsets", (0..=k).map(level_offset).collect::<Vec<_>>())?;
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        d.set_item("split_z", f32s(self.inner.split_z()).into_pyarray(py))?;
        d.set_item("split_phi", f32s(self.inner.split_phi()).into_pyarray(py))?;
        let leaf: Vec<f32> = self.inner.leaf_pdf().iter().map(|&p| crate::kernels::density_f32(p)).collect();
        d.set_item("leaf_pdf", leaf.into_pyarray(py))?;
        Ok(d)
    }

    #[getter]
    fn depth(&self) -> u32 {
        self.inner.depth()
    }
    #[getter]
    fn epsilon(&self) -> f64 {
        self.inner.epsilon()
    }
    #[getter]
    fn method(&self) -> &'static str {
        self.inner.method().name()
    }
    #[getter]
    fn order(&self) -> usize {
        self.order
    }
    #[getter]
    fn offset(&self) -> f64 {
        self.inner.offset()
    }
    #[getter]
    fn root_integral(&self) -> f64 {
        self.inner.root_integral()
    }
    #[getter]
    fn nbytes(&self) -> usize {
        self.inner.table_bytes()
    }
}

/// The product warp (environment x clamped cosine); see `mitsuba_plugin.ProductWarp`.
#[pyclass(name = "ProductWarp", module = "mitsuba_plugin._core", frozen)]
struct PyProductWarp {
    inner: ProductWarp,
}

/// Unit copies of `n x 3` normals; zero rows stay zero ("no normal"); non-finite ones are an error.
fn normals_arg(n: &[f64]) -> PyResult<Vec<f64>> {
    let mut out = n.to_vec();
    for (k, v) in out.chunks_mut(3).enumerate() {
        if !v.iter().all(|x| x.is_finite()) {
            return Err(value_error(ArgError::new("normals", format!("row {k} is {:?}; normals must be finite", &n[3 * k..3 * k + 3]))));
        }
        let m = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if m > 0.0 {
            normalise(v, m);
        }
    }
    Ok(out)
}

fn check_rows(name: &'static str, a: &[f64], b: &[f64], width: usize) -> PyResult<()> {
    if a.len() / 3 != b.len() / width {
        return Err(value_error(ArgError::new(name, format!("{} rows, but normals has {}", b.len() / width, a.len() / 3))));
    }
    Ok(())
}

/// The lobe of a `lobe_sharpness` argument: the cosine for `None`, else the glossy lobe of that sharpness.
fn lobe_shape(lobe_sharpness: Option<f64>) -> LobeShape {
    lobe_sharpness.map_or(LobeShape::Cosine, |sharpness| LobeShape::Glossy { sharpness })
}

#[pymethods]
impl PyProductWarp {
    #[new]
    #[pyo3(signature = (luminance, bins, cell_rows, epsilon, compensation, lobe_sharpness=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>, luminance: PyReadonlyArray2<'_, f64>, bins: i64, cell_rows: i64, epsilon: f64, compensation: f64,
        lobe_sharpness: Option<f64>,
    ) -> PyResult<Self> {
        let (h, w) = (luminance.shape()[0], luminance.shape()[1]);
        let l = contiguous("luminance", &luminance)?;
        if !(1..=MAX_BINS as i64).contains(&bins) {
            return Err(value_error(ArgError::new("bins", format!("{bins} is outside 1..={MAX_BINS}"))));
        }
        if !(1..=MAX_CELL_ROWS as i64).contains(&cell_rows) {
            return Err(value_error(ArgError::new("cell_rows", format!("{cell_rows} is outside 1..={MAX_CELL_ROWS}"))));
        }
        let inner = py
            .allow_threads(|| {
                let shape = lobe_shape(lobe_sharpness);
                ProductWarp::with_lobe(l, h, w, bins as usize, cell_rows as usize, epsilon, compensation, shape)
            })
            .map_err(value_error)?;
        Ok(Self { inner })
    }

    /// The batch kernels (or with `reference`, the f64 reference), over all cores, into fresh arrays
    /// or the caller's `out`. Normals may have any length (zero: none) and must be finite.
    #[pyo3(signature = (normals, u, out=None, reference=false))]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        normals: PyReadonlyArray2<'py, f64>,
        u: PyReadonlyArray2<'py, f64>,
        out: Option<SampleArrays<'py>>,
        reference: bool,
    ) -> PyResult<SampleArrays<'py>> {
        let n = contiguous("normals", &normals)?;
        let u = contiguous("u", &u)?;
        check_rows("u", n, u, 2)?;
        let m = u.len() / 2;
        let (dirs, pdf) = sample_outputs(py, out, m)?;
        {
            let (mut dw, mut pw) = (dirs.readwrite(), pdf.readwrite());
            let (d, p) = (dw.as_slice_mut().expect("contiguous"), pw.as_slice_mut().expect("contiguous"));
            let w = &self.inner;
            if reference {
                check_unit_square(u)?;
                let unit = normals_arg(n)?;
                py.allow_threads(|| {
                    d.par_chunks_mut(3).zip(p.par_iter_mut()).zip(unit.par_chunks(3).zip(u.par_chunks(2))).for_each(|((d, p), (n, u))| {
                        let (dir, pd) = w.sample([n[0], n[1], n[2]], [u[0], u[1]]);
                        d.copy_from_slice(&dir);
                        *p = pd;
                    })
                });
            } else {
                // One pass: the kernels check the normals, each chunk its u; only when something is
                // off does a second pass name it (or, for normals beyond float32's range, normalise).
                let isa = Isa::selected();
                let run = |n: &[f64], d: &mut [f64], p: &mut [f64]| {
                    d.par_chunks_mut(3 * BATCH_CHUNK)
                        .zip(p.par_chunks_mut(BATCH_CHUNK))
                        .zip(n.par_chunks(3 * BATCH_CHUNK).zip(u.par_chunks(2 * BATCH_CHUNK)))
                        .map(|((d, p), (n, u))| u.iter().all(|x| (0.0..1.0).contains(x)) && kernel_product::sample_chunk(w, isa, n, u, d, p))
                        .reduce(|| true, |a, b| a && b)
                };
                if !py.allow_threads(|| run(n, d, p)) {
                    check_unit_square(u)?;
                    let unit = normals_arg(n)?;
                    py.allow_threads(|| run(&unit, d, p));
                }
            }
        }
        Ok((dirs, pdf))
    }

    /// As `sample`: the kernels, or the f64 reference with `reference`. Directions must be finite and
    /// non-zero (any length).
    #[pyo3(signature = (normals, dirs, out=None, reference=false))]
    fn pdf<'py>(
        &self,
        py: Python<'py>,
        normals: PyReadonlyArray2<'py, f64>,
        dirs: PyReadonlyArray2<'py, f64>,
        out: Option<Bound<'py, PyArray1<f64>>>,
        reference: bool,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let n = contiguous("normals", &normals)?;
        let d = contiguous("dirs", &dirs)?;
        check_rows("dirs", n, d, 3)?;
        let m = d.len() / 3;
        let result = pdf_output(py, out, m)?;
        {
            let mut ow = result.readwrite();
            let o = ow.as_slice_mut().expect("contiguous");
            let w = &self.inner;
            if reference {
                let (unit_n, unit_d) = (normals_arg(n)?, unit_directions(d)?);
                py.allow_threads(|| {
                    o.par_iter_mut().zip(unit_n.par_chunks(3).zip(unit_d.par_chunks(3))).for_each(|(o, (n, d))| *o = w.pdf([n[0], n[1], n[2]], [d[0], d[1], d[2]]))
                });
            } else {
                // One pass; the kernels flag rows they cannot take (bad, or beyond float32's range),
                // and only then does a second pass name the bad row or normalise the inputs.
                let isa = Isa::selected();
                if !py.allow_threads(|| kernel_product::pdf_batch(w, isa, n, d, o)) {
                    let (unit_n, unit_d) = (normals_arg(n)?, unit_directions(d)?);
                    py.allow_threads(|| kernel_product::pdf_batch(w, isa, &unit_n, &unit_d, o));
                }
            }
        }
        Ok(result)
    }

    /// The normal bin of each row of `normals` (the cube-map cell, or `6 bins^2` for a zero row).
    fn bin_of<'py>(&self, py: Python<'py>, normals: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray1<u32>>> {
        let n = normals_arg(contiguous("normals", &normals)?)?;
        let bins = self.inner.bins();
        Ok(n.chunks(3).map(|n| bin_of([n[0], n[1], n[2]], bins) as u32).collect::<Vec<_>>().into_pyarray(py))
    }

    /// The warp of the same map and settings for another lobe, sharing this one's map tables: see
    /// `mitsuba_plugin.ProductWarp.for_lobe`.
    #[pyo3(signature = (lobe_sharpness=None))]
    fn for_lobe(&self, py: Python<'_>, lobe_sharpness: Option<f64>) -> PyResult<Self> {
        let shape = lobe_shape(lobe_sharpness);
        let inner = py.allow_threads(|| self.inner.for_lobe(shape)).map_err(value_error)?;
        Ok(Self { inner })
    }

    /// Whether `other` shares this warp's map tables (one was made from the other by `for_lobe`).
    fn shares_map(&self, other: &Self) -> bool {
        self.inner.shares_map(&other.inner)
    }

    /// The map tables in float32 as the Dr.Jit walk reads them: see `mitsuba_plugin.ProductWarp.map_tables32`.
    fn map_tables32<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray1<f32>>, Bound<'py, PyArray1<f32>>) {
        let (patches, pairs) = py.allow_threads(|| self.inner.drjit_map_tables());
        (patches.into_pyarray(py), pairs.into_pyarray(py))
    }

    /// Flat tables for Dr.Jit code: see `mitsuba_plugin.ProductWarp.tables`.
    #[pyo3(signature = (map_tables=true))]
    fn tables<'py>(&self, py: Python<'py>, map_tables: bool) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let w = &self.inner;
        d.set_item("bins", w.bins())?;
        d.set_item("epsilon", w.epsilon())?;
        d.set_item("compensation", w.compensation())?;
        d.set_item("grid", w.grid())?;
        let [cell_h, cell_w, cells_r, cells_c, cell_slots, patch_slots] = w.layout();
        for (k, v) in [("cell_h", cell_h), ("cell_w", cell_w), ("cells_r", cells_r), ("cells_c", cells_c), ("cell_slots", cell_slots), ("patch_slots", patch_slots)] {
            d.set_item(k, v)?;
        }
        d.set_item("cell_q", w.cell_q().to_vec().into_pyarray(py))?;
        d.set_item("cell_alias", w.cell_alias().to_vec().into_pyarray(py))?;
        d.set_item("cell_density", w.cell_density().to_vec().into_pyarray(py))?;
        if map_tables {
            d.set_item("patch_q", w.patch_q().to_vec().into_pyarray(py))?;
            d.set_item("patch_alias", w.patch_alias().to_vec().into_pyarray(py))?;
            d.set_item("texels", w.texels().to_vec().into_pyarray(py))?;
        }
        Ok(d)
    }

    #[getter]
    fn bins(&self) -> usize {
        self.inner.bins()
    }
    #[getter]
    fn epsilon(&self) -> f64 {
        self.inner.epsilon()
    }
    #[getter]
    fn compensation(&self) -> f64 {
        self.inner.compensation()
    }
    /// The glossy lobe's sharpness, or `None` for the cosine lobe.
    #[getter]
    fn lobe_sharpness(&self) -> Option<f64> {
        match self.inner.shape() {
            LobeShape::Cosine => None,
            LobeShape::Glossy { sharpness } => Some(sharpness),
        }
    }
    #[getter]
    fn nbytes(&self) -> usize {
        self.inner.table_bytes()
    }
}

impl PyRowIntegrals {
    /// A table's `(height, order, depth)`, each checked and named where out of range.
    fn checked_key(height: i64, order: i64, depth: i64) -> PyResult<(usize, usize, u32)> {
        if height < 1 {
            return Err(value_error(ArgError::new("height", format!("{height} is not a positive row count"))));
        }
        if order < 0 || order as usize > MAX_ORDER {
            return Err(value_error(ArgError::new("order", format!("{order} is outside 0..={MAX_ORDER}"))));
        }
        if depth < 0 || depth > MAX_DEPTH as i64 {
            return Err(value_error(ArgError::new("depth", format!("{depth} is outside 0..={MAX_DEPTH}"))));
        }
        Ok((height as usize, order as usize, depth as u32))
    }

    /// `coeffs` checked (finite, a square count) and of this table's order.
    fn coeffs_of_order<'a>(&self, coeffs: &'a PyReadonlyArray1<'_, f64>) -> PyResult<&'a [f64]> {
        let c = contiguous("coeffs", coeffs)?;
        let order = check_coeffs(c)?;
        if order != self.order {
            return Err(value_error(ArgError::new("coeffs", format!("are of order {order}; these row integrals are of order {}", self.order))));
        }
        Ok(c)
    }
}

/// The row Legendre integrals of one map height, SH order and warp depth, kept between `data`
/// updates of an emitter (`integrals::RowIntegrals`): `project` and `leaf_integrals` then give
/// `project_latlong` and `leaf_integrals` bit for bit without computing them.
#[pyclass(name = "RowIntegrals", module = "mitsuba_plugin._core", frozen)]
struct PyRowIntegrals {
    height: usize,
    order: usize,
    depth: u32,
    map: crate::integrals::RowIntegrals,
    leaves: crate::integrals::RowIntegrals,
}

#[pymethods]
impl PyRowIntegrals {
    #[new]
    fn new(py: Python<'_>, height: i64, order: i64, depth: i64) -> PyResult<Self> {
        let (h, o, d) = Self::checked_key(height, order, depth)?;
        let (map, leaves) = py.allow_threads(|| (crate::projection::map_rows(o, h), crate::integrals::leaf_rows(o, d)));
        Ok(Self { height: h, order: o, depth: d, map, leaves })
    }

    /// `project_latlong(values, order)` for a map of this height.
    fn project<'py>(&self, py: Python<'py>, values: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (v, h, w, order) = map_and_order(&values, self.order as i64)?;
        if h != self.height {
            return Err(value_error(ArgError::new("image", format!("has {h} rows; these row integrals are of {} rows", self.height))));
        }
        Ok(py.allow_threads(|| crate::projection::project_latlong_with(v, h, w, order, &self.map)).into_pyarray(py))
    }

    /// `leaf_integrals(coeffs, depth)` for coefficients of this order.
    fn leaf_integrals<'py>(&self, py: Python<'py>, coeffs: PyReadonlyArray1<'py, f64>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let c = self.coeffs_of_order(&coeffs)?;
        Ok(py.allow_threads(|| crate::integrals::leaf_integrals_with(c, self.order, self.depth, &self.leaves)).into_pyarray(py))
    }

    /// `SHWarp.robust_from_leaves(coeffs, self.leaf_integrals(coeffs), depth, epsilon)`, the leaves never
    /// leaving Rust.
    fn robust_warp(&self, py: Python<'_>, coeffs: PyReadonlyArray1<'_, f64>, epsilon: f64) -> PyResult<PyShWarp> {
        let c = self.coeffs_of_order(&coeffs)?;
        let inner = py
            .allow_threads(|| ShWarp::robust_from_leaves(crate::integrals::leaf_integrals_with(c, self.order, self.depth, &self.leaves), self.depth, epsilon))
            .map_err(value_error)?;
        Ok(PyShWarp { inner, order: self.order })
    }

    #[getter]
    fn key(&self) -> (usize, usize, u32) {
        (self.height, self.order, self.depth)
    }

    #[getter]
    fn nbytes(&self) -> usize {
        self.map.bytes() + self.leaves.bytes()
    }

    /// `RowIntegrals(height, order, depth).nbytes`, without making the table.
    #[staticmethod]
    fn bytes_for(height: i64, order: i64, depth: i64) -> PyResult<usize> {
        let (h, o, d) = Self::checked_key(height, order, depth)?;
        let table = crate::integrals::RowIntegrals::bytes_for;
        Ok(table(o, crate::projection::map_row_count(h)) + table(o, crate::integrals::leaf_row_count(d)))
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(project_latlong, m)?)?;
    m.add_function(wrap_pyfunction!(rgb_luminance, m)?)?;
    m.add_function(wrap_pyfunction!(band_energies, m)?)?;
    m.add_function(wrap_pyfunction!(project_map_frame, m)?)?;
    m.add_function(wrap_pyfunction!(irradiance_moments, m)?)?;
    m.add_function(wrap_pyfunction!(robust_leaf_pdfs, m)?)?;
    m.add_function(wrap_pyfunction!(rotate_map_frame, m)?)?;
    m.add_function(wrap_pyfunction!(eval_sh, m)?)?;
    m.add_function(wrap_pyfunction!(region_integral, m)?)?;
    m.add_function(wrap_pyfunction!(find_minimum, m)?)?;
    m.add_function(wrap_pyfunction!(leaf_integrals, m)?)?;
    m.add_function(wrap_pyfunction!(robust_leaf_pdf, m)?)?;
    m.add_function(wrap_pyfunction!(kernel_isa, m)?)?;
    m.add_class::<PyShWarp>()?;
    m.add_class::<PyProductWarp>()?;
    m.add_class::<PyRowIntegrals>()?;
    m.add("PRODUCT_MAX_BINS", MAX_BINS)?;
    m.add("PRODUCT_MAX_CELL_ROWS", MAX_CELL_ROWS)?;
    m.add("PRODUCT_LOBE_BOUND_SHARE", LOBE_BOUND_SHARE)?;
    m.add("MAX_ORDER", MAX_ORDER)?;
    m.add("MAX_DEPTH", MAX_DEPTH)?;
    m.add("NOISE_FLOOR", NOISE_FLOOR)?;
    m.add("OFFSET_MARGIN", OFFSET_MARGIN)?;
    m.add("EDGE_GUARD", EDGE_GUARD)?;
    Ok(())
}

//! Faster CPU forms of three candle operations the update spends much of
//! its time in, with the same sums in the same order, so that every result
//! is the same to the last bit.
//!
//! Candle sums over a leading or middle dimension element by element, with
//! an integer division per element to find where each one goes: the bias
//! gradients of the layers (a sum over rows) and the gated head's sums over
//! propositions took some 14 % of a training run. Here each is a loop over
//! rows adding whole rows, in the order candle adds them. Other devices and
//! dtypes take candle's own operations.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor,
};
use candle_nn::{Init, VarBuilder};

/// Whether the fast forms apply to `t`.
fn fast(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// The contiguous f32 values of a storage.
fn values<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: the input must be contiguous");
    };
    Ok(&storage.as_slice::<f32>()?[start..end])
}

/// `x + b` for `x` of any rank whose last dimension is `b`'s only one.
pub fn bias_add(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !fast(x) || b.rank() != 1 || x.dims().last() != Some(&b.dim(0)?) {
        return x.broadcast_add(b);
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}

struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "mqmt-bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, b) = (values(s1, l1, self.name())?, values(s2, l2, self.name())?);
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(b.len()) {
            out.extend(row.iter().zip(b).map(|(v, c)| v + c));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let rows = grad.contiguous()?.apply_op1_no_bwd(&SumRows)?;
        Ok((Some(grad.clone()), Some(rows)))
    }
}

/// The sum over every dimension but the last (the bias gradient).
struct SumRows;

impl CustomOp1 for SumRows {
    fn name(&self) -> &'static str {
        "mqmt-sum-rows"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(storage, layout, self.name())?;
        let width = layout.shape().dims().last().copied().unwrap_or(1);
        let mut out = vec![0f32; width];
        for row in x.chunks_exact(width) {
            for (o, v) in out.iter_mut().zip(row) {
                *o += v;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(width)))
    }
}

/// The sum over dimension 1 of a rank-3 tensor (rows × n × width → rows ×
/// width), what `x.sum(1)` gives.
pub fn sum_mid(x: &Tensor) -> Result<Tensor> {
    if !fast(x) || x.rank() != 3 {
        return x.sum(1);
    }
    x.contiguous()?.apply_op1(SumMid)
}

struct SumMid;

impl CustomOp1 for SumMid {
    fn name(&self) -> &'static str {
        "mqmt-sum-mid"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(storage, layout, self.name())?;
        let (rows, n, width) = layout.shape().dims3()?;
        let mut out = vec![0f32; rows * width];
        if n > 0 && width > 0 {
            for (o, block) in out.chunks_exact_mut(width).zip(x.chunks_exact(n * width)) {
                for row in block.chunks_exact(width) {
                    for (o, v) in o.iter_mut().zip(row) {
                        *o += v;
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((rows, width))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.unsqueeze(1)?.broadcast_as(x.shape())?))
    }
}

/// The FiLM head's modulation, fused: row r of the result is
/// relu(h\[t_r\] · scale\[c_r\] + shift\[c_r\]) for its transition t_r and class
/// c_r (`h`: transitions × width, `scale` and `shift`: classes × width).
/// One pass forward and one back, where the same with candle's operations
/// gathers rows × width twice and makes some ten passes over them.
pub fn film_rows(
    h: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
    transition: &Tensor,
    class: &Tensor,
) -> Result<Tensor> {
    if !(fast(h) && fast(scale) && fast(shift)) {
        let rows = (h.index_select(transition, 0)? * scale.index_select(class, 0)?)?;
        return (rows + shift.index_select(class, 0)?)?.relu();
    }
    let op = FilmRows {
        transition: transition.to_vec1::<u32>()?,
        class: class.to_vec1::<u32>()?,
    };
    h.contiguous()?
        .apply_op3(&scale.contiguous()?, &shift.contiguous()?, op)
}

struct FilmRows {
    transition: Vec<u32>,
    class: Vec<u32>,
}

impl CustomOp3 for FilmRows {
    fn name(&self) -> &'static str {
        "mqmt-film-rows"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let name = self.name();
        let (h, scale, shift) = (
            values(s1, l1, name)?,
            values(s2, l2, name)?,
            values(s3, l3, name)?,
        );
        let (transitions, width) = l1.shape().dims2()?;
        let classes = l2.shape().dims2()?.0;
        if l3.shape().dims2()? != (classes, width) || l2.shape().dims2()?.1 != width {
            candle_core::bail!("{name}: scale and shift must be classes × {width}");
        }
        let rows = self.transition.len();
        let mut out = Vec::with_capacity(rows * width);
        for (&t, &c) in self.transition.iter().zip(&self.class) {
            let (t, c) = (t as usize, c as usize);
            if t >= transitions || c >= classes {
                candle_core::bail!("{name}: row index out of range");
            }
            let (h, a, b) = (
                &h[t * width..][..width],
                &scale[c * width..][..width],
                &shift[c * width..][..width],
            );
            out.extend(
                h.iter()
                    .zip(a)
                    .zip(b)
                    .map(|((h, a), b)| (h * a + b).max(0.0)),
            );
        }
        Ok((CpuStorage::F32(out), Shape::from((rows, width))))
    }

    fn bwd(
        &self,
        h: &Tensor,
        scale: &Tensor,
        _shift: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (transitions, width) = h.dims2()?;
        let classes = scale.dim(0)?;
        let flat = |t: &Tensor| t.contiguous()?.flatten_all()?.to_vec1::<f32>();
        let (hv, av, rv, gv) = (flat(h)?, flat(scale)?, flat(res)?, flat(grad)?);
        let mut dh = vec![0f32; transitions * width];
        let mut da = vec![0f32; classes * width];
        let mut db = vec![0f32; classes * width];
        for (r, (&t, &c)) in self.transition.iter().zip(&self.class).enumerate() {
            let (t, c) = (t as usize, c as usize);
            let (g, out) = (&gv[r * width..][..width], &rv[r * width..][..width]);
            let (hr, ar) = (&hv[t * width..][..width], &av[c * width..][..width]);
            let dh = &mut dh[t * width..][..width];
            let (da, db) = (&mut da[c * width..][..width], &mut db[c * width..][..width]);
            for j in 0..width {
                if out[j] > 0.0 {
                    let g = g[j];
                    dh[j] += g * ar[j];
                    da[j] += g * hr[j];
                    db[j] += g;
                }
            }
        }
        let dev = h.device();
        Ok((
            Some(Tensor::from_vec(dh, (transitions, width), dev)?),
            Some(Tensor::from_vec(da, (classes, width), dev)?),
            Some(Tensor::from_vec(db, (classes, width), dev)?),
        ))
    }
}

/// A linear layer: `candle_nn::Linear` with [`bias_add`] for rows of
/// inputs.
#[derive(Clone, Debug)]
pub struct Linear(candle_nn::Linear);

/// A linear layer under `vb`, made by `candle_nn::linear` (the same names,
/// initialisation and order).
pub fn linear(inputs: usize, outputs: usize, vb: VarBuilder) -> Result<Linear> {
    candle_nn::linear(inputs, outputs, vb).map(Linear)
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match (x.rank(), self.0.bias()) {
            (2, Some(b)) => bias_add(&x.matmul(&self.0.weight().t()?)?, b),
            _ => self.0.forward(x),
        }
    }
}

/// A one-layer GRU, `candle_nn::rnn::GRU` (default configuration: Kaiming
/// weights, zero biases) with [`bias_add`].
#[derive(Clone, Debug)]
pub struct Gru {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
}

impl Gru {
    /// Its variables under `vb`, made as `candle_nn::rnn::gru` makes them.
    pub fn new(inputs: usize, hidden: usize, vb: VarBuilder) -> Result<Gru> {
        let kaiming = candle_nn::init::DEFAULT_KAIMING_UNIFORM;
        let w_ih = vb.get_with_hints((3 * hidden, inputs), "weight_ih_l0", kaiming)?;
        let w_hh = vb.get_with_hints((3 * hidden, hidden), "weight_hh_l0", kaiming)?;
        let b_ih = vb.get_with_hints(3 * hidden, "bias_ih_l0", Init::Const(0.))?;
        let b_hh = vb.get_with_hints(3 * hidden, "bias_hh_l0", Init::Const(0.))?;
        Ok(Gru {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            hidden,
        })
    }

    /// The zero state of `batch` sequences.
    pub fn zero_state(&self, batch: usize) -> Result<Tensor> {
        Tensor::zeros((batch, self.hidden), self.w_ih.dtype(), self.w_ih.device())?.contiguous()
    }

    /// One step: the next hidden state after `input` from `h`.
    pub fn step(&self, input: &Tensor, h: &Tensor) -> Result<Tensor> {
        let w_ih = bias_add(&input.matmul(&self.w_ih.t()?)?, &self.b_ih)?;
        let w_hh = bias_add(&h.matmul(&self.w_hh.t()?)?, &self.b_hh)?;
        let chunks_ih = w_ih.chunk(3, 1)?;
        let chunks_hh = w_hh.chunk(3, 1)?;
        let r = candle_nn::ops::sigmoid(&(&chunks_ih[0] + &chunks_hh[0])?)?;
        let z = candle_nn::ops::sigmoid(&(&chunks_ih[1] + &chunks_hh[1])?)?;
        let n = (&chunks_ih[2] + (r * &chunks_hh[2])?)?.tanh();
        (&z * h)? - ((&z - 1.)? * n)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::rnn::{GRUConfig, RNN};
    use candle_nn::{VarBuilder, VarMap};

    fn random(shape: &[usize], seed: u64) -> Var {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect()
    }

    /// The gradients of Σ t ⊙ w.
    fn weighted_grads(t: &Tensor, w: &Var) -> candle_core::backprop::GradStore {
        (t * w.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    /// The value and both gradients are candle's to the last bit, on a
    /// sum of many rows where the order of the additions shows.
    #[test]
    fn bias_add_is_candles_broadcast_add_bit_for_bit() {
        let (x, b) = (random(&[300, 7], 1), random(&[7], 2));
        let w = random(&[300, 7], 3);
        let ours = bias_add(x.as_tensor(), b.as_tensor()).unwrap();
        let theirs = x.broadcast_add(b.as_tensor()).unwrap();
        assert_eq!(bits(&ours), bits(&theirs));
        let g1 = weighted_grads(&ours, &w);
        let g2 = weighted_grads(&theirs, &w);
        for v in [&x, &b] {
            assert_eq!(bits(g1.get(v).unwrap()), bits(g2.get(v).unwrap()));
        }
        // A 3-d input sums the bias gradient over both leading dimensions.
        let x3 = random(&[4, 9, 7], 4);
        let g1 = bias_add(x3.as_tensor(), b.as_tensor())
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let g2 = x3
            .broadcast_add(b.as_tensor())
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let (g1, g2) = (g1.backward().unwrap(), g2.backward().unwrap());
        assert_eq!(bits(g1.get(&b).unwrap()), bits(g2.get(&b).unwrap()));
    }

    #[test]
    fn sum_mid_is_candles_sum_bit_for_bit() {
        for shape in [[5, 40, 6], [64, 27, 1], [3, 1, 4], [2, 0, 3]] {
            let x = random(&shape, 5);
            let w = random(&[shape[0], shape[2]], 6);
            let ours = sum_mid(x.as_tensor()).unwrap();
            let theirs = x.sum(1).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            assert_eq!(bits(&ours), bits(&theirs));
            let g1 = weighted_grads(&ours, &w);
            let g2 = weighted_grads(&theirs, &w);
            if shape[1] > 0 {
                assert_eq!(bits(g1.get(&x).unwrap()), bits(g2.get(&x).unwrap()));
            }
        }
        // A strided input is summed as its values, not its storage.
        let x = random(&[6, 5, 4], 7);
        let t = x.transpose(0, 2).unwrap();
        assert_eq!(bits(&sum_mid(&t).unwrap()), bits(&t.sum(1).unwrap()));
    }

    /// Our GRU and linear layer, on candle_nn's own variables, give its
    /// outputs and gradients to the last bit over a sequence.
    #[test]
    fn gru_and_linear_are_candle_nns_bit_for_bit() {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let theirs = candle_nn::rnn::gru(5, 8, GRUConfig::default(), vb.pp("g")).unwrap();
        let ours = Gru::new(5, 8, vb.pp("g")).unwrap();
        let their_lin = candle_nn::linear(8, 3, vb.pp("l")).unwrap();
        let our_lin = linear(8, 3, vb.pp("l")).unwrap();
        // The zero biases made nonzero, so that their gradients are tested.
        for var in vars.all_vars() {
            let dims = var.dims().to_vec();
            var.set(random(&dims, dims.iter().sum::<usize>() as u64).as_tensor())
                .unwrap();
        }
        let seq = random(&[40, 6, 5], 8);
        let (mut h1, mut h2) = (theirs.zero_state(40).unwrap(), ours.zero_state(40).unwrap());
        for t in 0..6 {
            let x = seq.narrow(1, t, 1).unwrap().squeeze(1).unwrap();
            h1 = theirs.step(&x, &h1).unwrap();
            h2 = ours.step(&x, &h2).unwrap();
        }
        let (y1, y2) = (
            their_lin.forward(h1.h()).unwrap(),
            our_lin.forward(&h2).unwrap(),
        );
        assert_eq!(bits(&y1), bits(&y2));
        let g1 = y1.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = y2.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let mut checked = 0;
        for var in vars.all_vars() {
            assert_eq!(bits(g1.get(&var).unwrap()), bits(g2.get(&var).unwrap()));
            checked += 1;
        }
        assert_eq!(checked, 6);
    }
}

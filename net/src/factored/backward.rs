//! The factored update's backward pass: the rows' loss and derivatives,
//! then the task network's, the trunk's and the GRU's gradients.

use super::spec::View;
use super::{Factored, sized, zeroed};
use crate::batch::Batch;
use crate::kernels::{self, FilmGrads, FilmRows, RowSel, gemm, sum_rows};

impl Factored {
    /// The loss, and every gradient into `self.grads`.
    pub(super) fn backward(&mut self, b: &Batch, o: &View<'_>, huber: f32, classes: usize) -> f32 {
        let spec = self.spec.clone();
        let n = b.transitions;
        let (w, rows) = (spec.width(), b.rows as f32);
        for g in &mut self.grads {
            g.fill(0.0);
        }
        // Rows: the Q-value of the action taken, its loss, and its
        // derivatives, in one pass.
        let last = self.pass_s.acts.len() - 1;
        let hs = &self.pass_s.acts[last];
        self.d_trunk.resize_with(spec.trunk.len(), Vec::new);
        let dh = zeroed(&mut self.d_trunk[last], n * w);
        let dm = zeroed(&mut self.d_mods, classes * 2 * w);
        let u = sized(&mut self.u, w);
        let (gw, rest) = self.grads.split_at_mut(spec.out.w + 1);
        let loss = kernels::film_loss_rows(
            FilmRows {
                h: hs,
                mods: &self.pass_s.mods,
                w: o.w(spec.out),
                b: o.b(spec.out),
                transition: &b.transition,
                class: &b.class,
            },
            &b.action,
            &self.y,
            huber,
            1.0 / rows,
            u,
            FilmGrads {
                dh,
                dmods: dm,
                dw: &mut gw[spec.out.w],
                db: &mut rest[0],
            },
        );
        self.film_backward(o, &b.encodings, classes);
        self.trunk_backward(o, n);
        self.gru_backward(o, n);
        (loss / b.rows as f64) as f32
    }

    /// The task network's gradients from the scale's and shift's.
    pub(super) fn film_backward(&mut self, o: &View<'_>, enc: &[f32], classes: usize) {
        let [t0, t1] = self.spec.task;
        let dm = &self.d_mods;
        let f = &self.pass_s.film_hidden;
        sum_rows(dm, &mut self.grads[t1.w + 1]);
        gemm(
            (t1.out, t1.inp, classes),
            &mut self.grads[t1.w],
            t1.inp,
            true,
            (dm, 1, t1.out),
            (f, t1.inp, 1),
        );
        let df = sized(&mut self.d_film, classes * t1.inp);
        gemm(
            (classes, t1.inp, t1.out),
            df,
            t1.inp,
            false,
            (dm, t1.out, 1),
            (o.w(t1), t1.inp, 1),
        );
        kernels::relu_backward(df, f);
        sum_rows(df, &mut self.grads[t0.w + 1]);
        gemm(
            (t0.out, t0.inp, classes),
            &mut self.grads[t0.w],
            t0.inp,
            true,
            (df, 1, t0.out),
            (enc, t0.inp, 1),
        );
    }

    /// The trunk's gradients from its output's, and z's into `d_z`.
    pub(super) fn trunk_backward(&mut self, o: &View<'_>, n: usize) {
        let spec = &self.spec;
        let acts = &self.pass_s.acts;
        for k in (0..spec.trunk.len()).rev() {
            let l = spec.trunk[k];
            let (lower, upper) = self.d_trunk.split_at_mut(k);
            let d = &mut upper[0];
            kernels::relu_backward(d, &acts[k]);
            sum_rows(d, &mut self.grads[l.w + 1]);
            if k > 0 {
                gemm(
                    (l.out, l.inp, n),
                    &mut self.grads[l.w],
                    l.inp,
                    true,
                    (d, 1, l.out),
                    (&acts[k - 1], l.inp, 1),
                );
                let prev = sized(&mut lower[k - 1], n * l.inp);
                gemm(
                    (n, l.inp, l.out),
                    prev,
                    l.inp,
                    false,
                    (d, l.out, 1),
                    (o.w(l), l.inp, 1),
                );
                continue;
            }
            // The observation's part, sparse, through its transpose.
            let gt = zeroed(&mut self.gt, spec.core * l.out);
            kernels::spmm_t(self.obs_s.view(), RowSel::all(n), d, l.out, gt);
            kernels::add_transposed(gt, l.out, spec.core, &mut self.grads[l.w], l.inp);
            if let Some(c) = spec.ctx {
                let z = &self.pass_s.z;
                gemm(
                    (l.out, c.hidden, n),
                    &mut self.grads[l.w][spec.core..],
                    l.inp,
                    true,
                    (d, 1, l.out),
                    (z, c.hidden, 1),
                );
                let dz = sized(&mut self.d_z, n * c.hidden);
                gemm(
                    (n, c.hidden, l.out),
                    dz,
                    c.hidden,
                    false,
                    (d, l.out, 1),
                    (&o.w(l)[spec.core..], l.inp, 1),
                );
            }
        }
    }

    /// The GRU's gradients through its window for s, from z's.
    pub(super) fn gru_backward(&mut self, o: &View<'_>, n: usize) {
        let Some(c) = self.spec.ctx else {
            return;
        };
        let (hid, g3) = (c.hidden, 3 * c.hidden);
        let w_hh = o.p[c.at + 1];
        let dh = &mut self.d_z;
        let dgi = sized(&mut self.dgi, n * g3);
        let dgh = sized(&mut self.dgh, n * g3);
        let gt = zeroed(&mut self.gt, c.step * g3);
        let [g_ih, g_hh, gb_ih, gb_hh] = &mut self.grads[c.at..c.at + 4] else {
            unreachable!("the GRU has four parameters");
        };
        for t in (0..c.len).rev() {
            let tape_h = &self.tape.h[t * n * hid..][..n * hid];
            kernels::gru_step_backward(
                hid,
                dh,
                &self.tape.ruc[t * n * g3..][..n * g3],
                tape_h,
                &self.tape.gh[t * n * g3..][..n * g3],
                dgi,
                dgh,
            );
            // dh += dgh · W_hh; dW_hh += dghᵀ · h.
            gemm((n, hid, g3), dh, hid, true, (dgh, g3, 1), (w_hh, hid, 1));
            gemm(
                (g3, hid, n),
                g_hh,
                hid,
                true,
                (dgh, 1, g3),
                (tape_h, hid, 1),
            );
            sum_rows(dgh, gb_hh);
            sum_rows(dgi, gb_ih);
            let rows = RowSel {
                first: t,
                stride: c.len + 1,
                count: n,
            };
            kernels::spmm_t(self.steps.view(), rows, dgi, g3, gt);
        }
        kernels::add_transposed(gt, g3, c.step, g_ih, c.step);
    }
}

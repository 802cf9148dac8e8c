//! The factored update's forward passes: the context GRU over the shared
//! windows, the trunk, each class's modulation, and the targets y.

use candle_core::Result;

use super::spec::{Ctx, Lin, Pass, Sparse, Spec, Tape, Transposed, View};
use super::{Factored, Which, fill_rows, sized, zeroed};
use crate::batch::Batch;
use crate::kernels::{self, FilmRows, GruStep, RowSel, gemm};

impl Factored {
    /// The GRU over each transition's windows `offsets[k]..offsets[k] + L`
    /// of the L + 1 steps whose input products are `gi`, from a zero
    /// state, all windows in one product a step: z of window k for
    /// transition i at row k·n + i of `z`. With `tape`, window 0's tape.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn gru(
        c: Ctx,
        n: usize,
        p: &View<'_>,
        gi: &[f32],
        offsets: &[usize],
        gh: &mut Vec<f32>,
        h: &mut Vec<f32>,
        z: &mut Vec<f32>,
        mut tape: Option<&mut Tape>,
    ) {
        let (hid, g3) = (c.hidden, 3 * c.hidden);
        let rows = offsets.len() * n;
        let (w_hh, b_hh) = (p.p[c.at + 1], p.p[c.at + 3]);
        let state = zeroed(h, rows * hid);
        let next = sized(z, rows * hid);
        if let Some(t) = tape.as_deref_mut() {
            sized(&mut t.h, c.len * n * hid);
            sized(&mut t.ruc, c.len * n * g3);
            sized(&mut t.gh, c.len * n * g3);
        }
        let gh = sized(gh, rows * g3);
        for t in 0..c.len {
            fill_rows(gh, b_hh);
            gemm(
                (rows, g3, hid),
                gh,
                g3,
                true,
                (state, hid, 1),
                (w_hh, 1, hid),
            );
            for (k, &offset) in offsets.iter().enumerate() {
                let (hs, ghs) = (
                    &state[k * n * hid..][..n * hid],
                    &gh[k * n * g3..][..n * g3],
                );
                let step = GruStep {
                    gi: &gi[(offset + t) * g3..],
                    gi_stride: (c.len + 1) * g3,
                    gh: ghs,
                    h: hs,
                    hidden: hid,
                };
                let out = &mut next[k * n * hid..][..n * hid];
                match tape.as_deref_mut().filter(|_| k == 0) {
                    Some(tp) => {
                        tp.h[t * n * hid..][..n * hid].copy_from_slice(hs);
                        tp.gh[t * n * g3..][..n * g3].copy_from_slice(ghs);
                        kernels::gru_step(step, out, Some(&mut tp.ruc[t * n * g3..][..n * g3]));
                    }
                    None => kernels::gru_step(step, out, None),
                }
            }
            state.copy_from_slice(next);
        }
    }

    /// The trunk over the sparse observations `obs` and z, into
    /// `pass.acts`.
    pub(super) fn trunk(
        spec: &Spec,
        p: &View<'_>,
        wt: &Transposed,
        obs: &Sparse,
        n: usize,
        pass: &mut Pass,
    ) {
        pass.acts.resize_with(spec.trunk.len(), Vec::new);
        let (first, rest) = pass.acts.split_at_mut(1);
        let l0 = spec.trunk[0];
        let y = sized(&mut first[0], n * l0.out);
        fill_rows(y, p.b(l0));
        kernels::spmm(obs.view(), RowSel::all(n), &wt.w0, l0.out, y);
        if let Some(c) = spec.ctx {
            gemm(
                (n, l0.out, c.hidden),
                y,
                l0.out,
                true,
                (&pass.z, c.hidden, 1),
                (&p.w(l0)[spec.core..], 1, l0.inp),
            );
        }
        kernels::relu(y);
        let mut prev: &[f32] = &first[0];
        for (l, act) in spec.trunk[1..].iter().zip(rest.iter_mut()) {
            let y = sized(act, n * l.out);
            fill_rows(y, p.b(*l));
            gemm(
                (n, l.out, l.inp),
                y,
                l.out,
                true,
                (prev, l.inp, 1),
                (p.w(*l), 1, l.inp),
            );
            kernels::relu(y);
            prev = y;
        }
    }

    /// Each class's scale (1 + the task network's first half) and shift.
    pub(super) fn modulation(
        spec: &Spec,
        p: &View<'_>,
        enc: &[f32],
        classes: usize,
        pass: &mut Pass,
    ) {
        let [t0, t1] = spec.task;
        let f = sized(&mut pass.film_hidden, classes * t0.out);
        fill_rows(f, p.b(t0));
        gemm(
            (classes, t0.out, t0.inp),
            f,
            t0.out,
            true,
            (enc, t0.inp, 1),
            (p.w(t0), 1, t0.inp),
        );
        kernels::relu(f);
        let m = sized(&mut pass.mods, classes * t1.out);
        fill_rows(m, p.b(t1));
        gemm(
            (classes, t1.out, t1.inp),
            m,
            t1.out,
            true,
            (f, t1.inp, 1),
            (p.w(t1), 1, t1.inp),
        );
        let width = t1.out / 2;
        for row in m.chunks_exact_mut(t1.out) {
            for s in &mut row[..width] {
                *s += 1.0;
            }
        }
    }

    /// One network's forward pass over a set of transitions.
    pub(super) fn pass(&mut self, which: Which, p: &View<'_>, b: &Batch, classes: usize) {
        let spec = &self.spec;
        let n = b.transitions;
        let (pass, wt, obs) = match which {
            Which::OnlineS => (&mut self.pass_s, &self.online_t, &self.obs_s),
            Which::OnlineNext => (&mut self.pass_next, &self.online_t, &self.obs_next),
            Which::TargetNext => (&mut self.pass_target, &self.target_t, &self.obs_next),
        };
        Factored::trunk(spec, p, wt, obs, n, pass);
        match which {
            // θ's scale and shift are those of s.
            Which::OnlineNext => {}
            Which::OnlineS => Factored::modulation(spec, p, &b.encodings, classes, pass),
            // θ⁻'s change only when θ⁻ is written.
            Which::TargetNext => {
                let key = (self.target_epoch, &b.encodings);
                if self.target_mods_of.as_ref().map(|(e, enc)| (*e, enc)) != Some(key) {
                    Factored::modulation(spec, p, &b.encodings, classes, pass);
                    self.target_mods_of = Some((self.target_epoch, b.encodings.clone()));
                }
            }
        }
    }

    /// The GRU's input products of every step, for θ and θ⁻.
    pub(super) fn input_products(&mut self, o: &View<'_>, t: &View<'_>) {
        let Some(c) = self.spec.ctx else {
            return;
        };
        let rows = self.steps.rows();
        let g3 = 3 * c.hidden;
        for (gi, p, wt) in [
            (&mut self.gi_online, o, &self.online_t),
            (&mut self.gi_target, t, &self.target_t),
        ] {
            let y = sized(gi, rows * g3);
            fill_rows(y, p.p[c.at + 2]);
            kernels::spmm(self.steps.view(), RowSel::all(rows), &wt.ih, g3, y);
        }
    }

    /// Every forward pass, and the targets y.
    pub(super) fn forward(
        &mut self,
        b: &Batch,
        o: &View<'_>,
        t: &View<'_>,
        gamma: f32,
        bounds: bool,
    ) -> Result<()> {
        let classes = b.encodings.len() / self.spec.enc.max(1);
        self.input_products(o, t);
        self.contexts(b.transitions, o, t);
        self.pass(Which::OnlineS, o, b, classes);
        self.pass(Which::OnlineNext, o, b, classes);
        self.pass(Which::TargetNext, t, b, classes);
        self.targets(b, (o, t), gamma, bounds);
        Ok(())
    }

    /// The context z of s and of s' under θ (with the tape for s), and z'
    /// under θ⁻, for `n` transitions.
    fn contexts(&mut self, n: usize, o: &View<'_>, t: &View<'_>) {
        if let Some(c) = self.spec.ctx {
            // z for s and s' under θ (with the tape for s), z' under θ⁻.
            Factored::gru(
                c,
                n,
                o,
                &self.gi_online,
                &[0, 1],
                &mut self.gh,
                &mut self.h,
                &mut self.z_online,
                Some(&mut self.tape),
            );
            let zs = &self.z_online;
            sized(&mut self.pass_s.z, n * c.hidden).copy_from_slice(&zs[..n * c.hidden]);
            sized(&mut self.pass_next.z, n * c.hidden).copy_from_slice(&zs[n * c.hidden..]);
            Factored::gru(
                c,
                n,
                t,
                &self.gi_target,
                &[1],
                &mut self.gh,
                &mut self.h,
                &mut self.pass_target.z,
                None,
            );
        }
    }

    /// Each row's target y: its reward, plus γ times θ⁻'s value of θ's
    /// best action at s' where it bootstraps, clamped into the row's
    /// bounds when `bounds` (double DQN).
    fn targets(&mut self, b: &Batch, (o, t): (&View<'_>, &View<'_>), gamma: f32, bounds: bool) {
        let spec = &self.spec;
        let (w, a) = (spec.width(), spec.actions);
        let u = sized(&mut self.u, w);
        let q = sized(&mut self.q, 2 * b.rows * a);
        let (q_online, q_target) = q.split_at_mut(b.rows * a);
        let last = |p: &Pass| -> usize { p.acts.len() - 1 };
        fn rows<'a>(
            h: &'a [f32],
            mods: &'a [f32],
            p: &'a View<'_>,
            out: Lin,
            b: &'a Batch,
        ) -> FilmRows<'a> {
            FilmRows {
                h,
                mods,
                w: p.w(out),
                b: p.b(out),
                transition: &b.transition,
                class: &b.next_class,
            }
        }
        let (hn, ht) = (
            &self.pass_next.acts[last(&self.pass_next)],
            &self.pass_target.acts[last(&self.pass_target)],
        );
        kernels::film_q_rows(rows(hn, &self.pass_s.mods, o, spec.out, b), u, q_online);
        kernels::film_q_rows(
            rows(ht, &self.pass_target.mods, t, spec.out, b),
            u,
            q_target,
        );
        let bounded = bounds && !b.low.is_empty();
        let y = sized(&mut self.y, b.rows);
        for (r, (qo, qt)) in q_online
            .chunks_exact(a)
            .zip(q_target.chunks_exact(a))
            .enumerate()
        {
            // The first of the greatest, as candle's argmax.
            let mut best = 0;
            for (k, &v) in qo.iter().enumerate() {
                if v > qo[best] {
                    best = k;
                }
            }
            let mut v = b.reward[r] + (qt[best] * b.bootstrap[r]) * gamma;
            if bounded {
                v = v.max(b.low[r]).min(b.high[r]);
            }
            y[r] = v;
        }
    }
}

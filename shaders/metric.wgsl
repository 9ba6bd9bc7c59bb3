// Metric weights and robust kernels: WGSL twin of src/metric.rs (`quadric_lambda`,
// `robust_weight_cost`; kernel codes are `RobustKernel::code`).

// λ of one principal direction for signed distance `d` and curvature `kappa`.
fn quadric_lambda(d: f32, kappa: f32) -> f32 {
    let dk = d * kappa;
    if (dk <= 0.0) {
        let a = -dk;
        return a / (1.0 + a);
    }
    return 0.0;
}

// IRLS weight w(e) (x) and cost ρ(e) (y) of a residual norm e ≥ 0 under `kernel`, scale `s`.
fn robust_weight_cost(kernel: u32, e: f32, s: f32) -> vec2<f32> {
    let e2 = e * e;
    let s2 = s * s;
    switch kernel {
        case 1u: {
            if (e <= s) {
                return vec2<f32>(1.0, e2);
            }
            return vec2<f32>(s / e, 2.0 * s * e - s2);
        }
        case 2u: {
            if (e <= s) {
                let u = 1.0 - e2 / s2;
                return vec2<f32>(u * u, s2 / 3.0 * (1.0 - u * u * u));
            }
            return vec2<f32>(0.0, s2 / 3.0);
        }
        case 3u: {
            let u = e2 / s2;
            return vec2<f32>(1.0 / (1.0 + u), s2 * log(1.0 + u));
        }
        case 4u: {
            let d = s2 + e2;
            return vec2<f32>(s2 * s2 / (d * d), s2 * e2 / d);
        }
        default: {
            return vec2<f32>(1.0, e2);
        }
    }
}

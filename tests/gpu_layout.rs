//! Every struct shared between Rust and WGSL has the same size and field offsets on both sides.
//! The WGSL side comes from naga's layouter on the parsed module, not from a comment.

use d2reg::gpu::shaders::ShaderModuleId;

/// (size, [(field, offset)]) of struct `name` in module `id`, as naga lays it out.
fn wgsl_layout(id: ShaderModuleId, name: &str) -> (u32, Vec<(String, u32)>) {
    let source = id.source();
    let module = naga::front::wgsl::parse_str(&source)
        .unwrap_or_else(|e| panic!("{}: {}", id.name(), e.emit_to_string(&source)));
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).expect("layout");
    let (handle, ty) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("struct {name} not found in {}", id.name()));
    let naga::TypeInner::Struct { members, .. } = &ty.inner else {
        panic!("{name} is not a struct");
    };
    let fields = members
        .iter()
        .map(|m| (m.name.clone().unwrap_or_default(), m.offset))
        .collect();
    (layouter[handle].size, fields)
}

/// Asserts that Rust type `$t` matches WGSL struct `$wgsl` in module `$id`, field by field in
/// order.
macro_rules! assert_layout {
    ($id:expr, $wgsl:literal, $t:ty, [$($field:ident),* $(,)?]) => {{
        let (size, fields) = wgsl_layout($id, $wgsl);
        assert_eq!(
            std::mem::size_of::<$t>() as u32, size,
            "size of {} (Rust) vs {} (WGSL)", stringify!($t), $wgsl
        );
        let rust: Vec<(String, u32)> = vec![
            $((stringify!($field).to_string(), std::mem::offset_of!($t, $field) as u32)),*
        ];
        assert_eq!(rust, fields, "fields of {} (Rust) vs {} (WGSL)", stringify!($t), $wgsl);
    }};
}

#[test]
fn reduce_params_match() {
    assert_layout!(
        ShaderModuleId::Reduce,
        "ReduceParams",
        d2reg::gpu::reduce::ReduceParams,
        [rows, width, rows_per_group, _pad]
    );
}

const LINEARIZE_MODULES: [ShaderModuleId; 4] = [
    ShaderModuleId::LinearizeSubgroup,
    ShaderModuleId::LinearizeTree,
    ShaderModuleId::LinearizeSubgroupSplit,
    ShaderModuleId::LinearizeTreeSplit,
];

#[test]
fn linearize_structs_match() {
    for id in LINEARIZE_MODULES {
        assert_layout!(
            id,
            "LinearizeParams",
            d2reg::cpu::linearize::LinearizeParams,
            [rows, max_dist2, scale, metric, kernel, n_points, pad]
        );
        assert_layout!(
            id,
            "LinearizeDispatch",
            d2reg::gpu::backend::LinearizeDispatch,
            [points_per_thread, groups, n_poses, pad]
        );
        assert_layout!(
            id,
            "GridParams",
            d2reg::field::GridParams,
            [lo, inv_cell, dims, cell, bricks, band_cells]
        );
        assert_layout!(
            id,
            "ModelPoint",
            d2reg::field::ModelPoint,
            [p, k1, n, k2, e1, r2]
        );
    }
}

#[test]
fn field_split_matches() {
    for id in [
        ShaderModuleId::LinearizeSubgroupSplit,
        ShaderModuleId::LinearizeTreeSplit,
    ] {
        assert_layout!(
            id,
            "FieldSplit",
            d2reg::gpu::backend::FieldSplit,
            [top, cells, model, neighbors]
        );
    }
}

/// Binding numbers of the module-scope variables named `names` in module `id`.
fn wgsl_bindings(id: ShaderModuleId, names: &[String]) -> Vec<u32> {
    let source = id.source();
    let module = naga::front::wgsl::parse_str(&source).unwrap();
    names
        .iter()
        .map(|n| {
            let (_, v) = module
                .global_variables
                .iter()
                .find(|(_, v)| v.name.as_deref() == Some(n.as_str()))
                .unwrap_or_else(|| panic!("{n} not in {}", id.name()));
            v.binding.as_ref().expect("a binding").binding
        })
        .collect()
}

#[test]
fn split_bindings_are_where_the_host_binds_them() {
    // DeviceField::entries binds part k > 0 of array i (top, cells, model, neighbors) at
    // 11 + 3 i + (k - 1), part 0 where the one-binding module has the whole array, and the
    // FieldSplit uniform at 10.
    let parts = d2reg::gpu::backend::MAX_FIELD_PARTS;
    for id in [
        ShaderModuleId::LinearizeSubgroupSplit,
        ShaderModuleId::LinearizeTreeSplit,
    ] {
        for (i, (name, whole)) in [("top", 2), ("cells", 3), ("model", 4), ("neighbors", 5)]
            .into_iter()
            .enumerate()
        {
            let names: Vec<String> = (0..parts).map(|k| format!("{name}_{k}")).collect();
            let expect: Vec<u32> = std::iter::once(whole)
                .chain((1..parts).map(|k| (11 + i * (parts - 1) + k - 1) as u32))
                .collect();
            assert_eq!(wgsl_bindings(id, &names), expect, "{name} in {}", id.name());
            let single = if id.needs_subgroups() {
                ShaderModuleId::LinearizeSubgroup
            } else {
                ShaderModuleId::LinearizeTree
            };
            assert_eq!(wgsl_bindings(single, &[name.to_string()]), vec![whole]);
        }
        assert_eq!(wgsl_bindings(id, &["split".to_string()]), vec![10]);
    }
    // The storage buffers each entry point of the split module uses: what the backend checks
    // the device for (SPLIT_STORAGE_BUFFERS), and 7 for the one-binding module (what
    // GpuContext requires of every device).
    for entry in ["linearize", "residual_norms"] {
        assert_eq!(
            storage_buffers_used(ShaderModuleId::LinearizeTreeSplit, entry),
            d2reg::gpu::backend::SPLIT_STORAGE_BUFFERS as usize,
            "{entry}"
        );
        assert_eq!(
            storage_buffers_used(ShaderModuleId::LinearizeTree, entry),
            7,
            "{entry}"
        );
    }
}

/// Storage buffers that entry point `entry` of module `id` (one without subgroups) uses.
fn storage_buffers_used(id: ShaderModuleId, entry: &str) -> usize {
    let source = id.source();
    let module = naga::front::wgsl::parse_str(&source).unwrap();
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .expect("valid");
    let index = module
        .entry_points
        .iter()
        .position(|e| e.name == entry)
        .unwrap_or_else(|| panic!("no entry point {entry}"));
    let uses = info.get_entry_point(index);
    module
        .global_variables
        .iter()
        .filter(|(h, v)| {
            matches!(v.space, naga::AddressSpace::Storage { .. }) && !uses[*h].is_empty()
        })
        .count()
}

#[test]
fn split_build_bindings_are_where_the_host_binds_them() {
    // GpuBackend::build_field_gpu binds part k > 0 of input i (points, occ_top, occ_cells) at
    // 10 + 3 i + (k - 1), part 0 where the one-binding build module has the whole input
    // (1-3), the runs and order whole at 4 and 5 in both modules, and the FieldBuildSplit
    // uniform at 9.
    let parts = d2reg::gpu::backend::MAX_FIELD_PARTS;
    let id = ShaderModuleId::FieldBuildSplit;
    for (i, name) in ["points", "occ_top", "occ_cells"].into_iter().enumerate() {
        let whole = 1 + i as u32;
        let names: Vec<String> = (0..parts).map(|k| format!("{name}_{k}")).collect();
        let expect: Vec<u32> = std::iter::once(whole)
            .chain((1..parts).map(|k| (10 + i * (parts - 1) + k - 1) as u32))
            .collect();
        assert_eq!(wgsl_bindings(id, &names), expect, "{name}");
        assert_eq!(
            wgsl_bindings(ShaderModuleId::FieldBuild, &[name.to_string()]),
            vec![whole],
            "{name} in the one-binding build"
        );
    }
    for (name, at) in [("run_start", 4), ("sorted", 5)] {
        for m in [id, ShaderModuleId::FieldBuild] {
            assert_eq!(wgsl_bindings(m, &[name.to_string()]), vec![at], "{name}");
        }
    }
    assert_eq!(wgsl_bindings(id, &["build_split".to_string()]), vec![9]);
    assert_eq!(
        storage_buffers_used(id, "field_build"),
        d2reg::gpu::backend::SPLIT_BUILD_STORAGE_BUFFERS as usize
    );
    assert_eq!(
        storage_buffers_used(ShaderModuleId::FieldBuild, "field_build"),
        7
    );
    assert_layout!(
        id,
        "FieldBuildSplit",
        d2reg::gpu::backend::FieldBuildSplit,
        [points, occ_top, occ_cells, pad]
    );
}

#[test]
fn field_build_structs_match() {
    let id = ShaderModuleId::FieldBuild;
    assert_layout!(
        id,
        "GridParams",
        d2reg::field::GridParams,
        [lo, inv_cell, dims, cell, bricks, band_cells]
    );
    assert_layout!(
        id,
        "ModelPoint",
        d2reg::field::ModelPoint,
        [p, k1, n, k2, e1, r2]
    );
    assert_layout!(
        id,
        "FieldBuildDispatch",
        d2reg::gpu::backend::FieldBuildDispatch,
        [n_bricks, groups, first, out_first]
    );
}

/// The value of WGSL `const name: u32` in module `id`.
fn wgsl_u32_const(id: ShaderModuleId, name: &str) -> u32 {
    let source = id.source();
    let module = naga::front::wgsl::parse_str(&source).unwrap();
    let (_, c) = module
        .constants
        .iter()
        .find(|(_, c)| c.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("const {name} not in {}", id.name()));
    match module.global_expressions[c.init] {
        naga::Expression::Literal(naga::Literal::U32(v)) => v,
        ref e => panic!("{name} is not a u32 literal: {e:?}"),
    }
}

#[test]
fn shared_constants_match() {
    use d2reg::field;
    for id in LINEARIZE_MODULES {
        let c = |n| wgsl_u32_const(id, n) as usize;
        assert_eq!(c("PARTIAL_LEN"), d2reg::cpu::linearize::PARTIAL_LEN);
        assert_eq!(c("MODEL_NEIGHBORS"), field::MODEL_NEIGHBORS);
        assert_eq!(c("MAX_DESCENT") as u32, field::MAX_DESCENT);
    }
    for id in [ShaderModuleId::LinearizeTree, ShaderModuleId::FieldBuild] {
        assert_eq!(wgsl_u32_const(id, "BRICK"), field::BRICK);
        assert_eq!(wgsl_u32_const(id, "BRICK_CELLS"), field::BRICK_CELLS);
        assert_eq!(wgsl_u32_const(id, "EMPTY"), field::EMPTY);
    }
}

#[test]
fn pose_likelihood_structs_and_constants_match() {
    use d2reg::cameras::pose_likelihood as pl;
    let id = ShaderModuleId::PoseLikelihood;
    assert_layout!(id, "Particle", pl::Particle, [q, t]);
    assert_layout!(id, "PairInput", pl::PairInput, [sigma, zj, zi]);
    assert_layout!(
        id,
        "LikelihoodParams",
        pl::LikelihoodParams,
        [n_particles, per_pair, inv_sigma_image, inv_sigma_depth]
    );
    assert_eq!(
        wgsl_u32_const(id, "LIKELIHOOD_WG"),
        d2reg::cameras::gpu::LIKELIHOOD_WG
    );
    let source = id.source();
    let module = naga::front::wgsl::parse_str(&source).unwrap();
    let (_, c) = module
        .constants
        .iter()
        .find(|(_, c)| c.name.as_deref() == Some("BEHIND"))
        .expect("BEHIND");
    match module.global_expressions[c.init] {
        naga::Expression::Literal(naga::Literal::F32(v)) => assert_eq!(v, pl::BEHIND),
        ref e => panic!("BEHIND is not an f32 literal: {e:?}"),
    }
}

#[test]
fn fit_foot_points_structs_and_constants_match() {
    use d2reg::fit::gpu as fg;
    let id = ShaderModuleId::FitFootPoints;
    assert_layout!(
        id,
        "FootParams",
        fg::FootParams,
        [
            n_points,
            n_samples,
            degree,
            n_ctrl,
            n_knots,
            periodic,
            method,
            dim,
            lo,
            hi,
            max_step,
            normal_sign
        ]
    );
    assert_layout!(
        id,
        "FootRecord",
        fg::FootRecord,
        [x, normal, a0, a1, w0, w1]
    );
    assert_eq!(wgsl_u32_const(id, "FOOT_WG"), fg::FOOT_WG);
    assert_eq!(
        wgsl_u32_const(id, "MAX_ORDER") as usize,
        d2reg::fit::bspline::MAX_DEGREE + 1
    );
}

#[test]
fn the_layout_check_can_fail() {
    // A Rust struct with a different field order must not pass.
    #[repr(C)]
    #[allow(dead_code)]
    struct Swapped {
        width: u32,
        rows: u32,
        rows_per_group: u32,
        _pad: u32,
    }
    let r = std::panic::catch_unwind(|| {
        assert_layout!(
            ShaderModuleId::Reduce,
            "ReduceParams",
            Swapped,
            [width, rows, rows_per_group, _pad]
        );
    });
    assert!(r.is_err());
}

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

#[test]
fn linearize_structs_match() {
    for id in [
        ShaderModuleId::LinearizeSubgroup,
        ShaderModuleId::LinearizeTree,
    ] {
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
        [n_bricks, groups, pad0, pad1]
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
    for id in [
        ShaderModuleId::LinearizeSubgroup,
        ShaderModuleId::LinearizeTree,
    ] {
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

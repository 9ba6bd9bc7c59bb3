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

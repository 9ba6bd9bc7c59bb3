//! The WGSL sources in `shaders/` and the shader modules built from them.
//!
//! A module is the concatenation of one or more files (shared helpers first), so that helpers
//! exist once and variants (subgroup or workgroup-memory reductions) differ only in the file that
//! differs. `tests/gpu_shaders.rs` validates every module with naga and checks that every file in
//! `shaders/` is listed in [`FILES`] and used by some module.

/// One WGSL file of `shaders/`, embedded at compile time.
#[derive(Clone, Copy, Debug)]
pub struct ShaderFile {
    /// File name inside `shaders/`.
    pub name: &'static str,
    /// Its text.
    pub source: &'static str,
}

/// Every file in `shaders/`.
pub const FILES: &[ShaderFile] = &[ShaderFile {
    name: "reduce.wgsl",
    source: include_str!("../../shaders/reduce.wgsl"),
}];

/// A shader module d2reg compiles: which files it concatenates and what it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderModuleId {
    /// Column sums of a row-major matrix (`reduce.wgsl`).
    Reduce,
}

impl ShaderModuleId {
    /// Every module, for validation.
    pub const ALL: &'static [ShaderModuleId] = &[ShaderModuleId::Reduce];

    /// The module's name (used as its label and in error messages).
    pub fn name(self) -> &'static str {
        match self {
            ShaderModuleId::Reduce => "reduce",
        }
    }

    /// The files it concatenates, in order.
    pub fn files(self) -> &'static [&'static str] {
        match self {
            ShaderModuleId::Reduce => &["reduce.wgsl"],
        }
    }

    /// Whether it uses subgroup operations (needs [`wgpu::Features::SUBGROUP`]).
    pub fn needs_subgroups(self) -> bool {
        match self {
            ShaderModuleId::Reduce => false,
        }
    }

    /// The module's WGSL text.
    pub fn source(self) -> String {
        let mut out = String::new();
        for name in self.files() {
            // Every name in `files()` is in FILES; the shader test checks it.
            if let Some(f) = FILES.iter().find(|f| f.name == *name) {
                out.push_str("// ---- ");
                out.push_str(f.name);
                out.push_str(" ----\n");
                out.push_str(f.source);
                out.push('\n');
            }
        }
        out
    }
}

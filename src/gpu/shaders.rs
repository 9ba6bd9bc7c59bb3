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

macro_rules! shader_file {
    ($name:literal) => {
        ShaderFile {
            name: $name,
            source: include_str!(concat!("../../shaders/", $name)),
        }
    };
}

/// Every file in `shaders/`.
pub const FILES: &[ShaderFile] = &[
    shader_file!("field.wgsl"),
    shader_file!("field_access.wgsl"),
    shader_file!("field_access_split.wgsl"),
    shader_file!("metric.wgsl"),
    shader_file!("field_build_access.wgsl"),
    shader_file!("field_build_access_split.wgsl"),
    shader_file!("field_build.wgsl"),
    shader_file!("linearize.wgsl"),
    shader_file!("linearize_reduce_subgroup.wgsl"),
    shader_file!("linearize_reduce_tree.wgsl"),
    shader_file!("reduce.wgsl"),
    shader_file!("pose_likelihood.wgsl"),
    shader_file!("fit_foot_points.wgsl"),
];

/// A shader module d2reg compiles: which files it concatenates and what it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderModuleId {
    /// Field build, one workgroup per band brick (`field.wgsl` + `field_build_access.wgsl` +
    /// `field_build.wgsl`).
    FieldBuild,
    /// [`Self::FieldBuild`] with its inputs split over several storage bindings each
    /// (`field_build_access_split.wgsl`; needs
    /// [`crate::gpu::backend::SPLIT_BUILD_STORAGE_BUFFERS`] storage buffers per shader stage).
    FieldBuildSplit,
    /// Linearize with a subgroup reduction (needs [`wgpu::Features::SUBGROUP`]).
    LinearizeSubgroup,
    /// Linearize with a workgroup-memory tree reduction (any device).
    LinearizeTree,
    /// [`Self::LinearizeSubgroup`] on a field whose arrays are split over several storage
    /// bindings each (`field_access_split.wgsl`; needs
    /// [`crate::gpu::backend::SPLIT_STORAGE_BUFFERS`] storage buffers per shader stage).
    LinearizeSubgroupSplit,
    /// [`Self::LinearizeTree`] on a split field.
    LinearizeTreeSplit,
    /// Column sums of a row-major matrix (`reduce.wgsl`).
    Reduce,
    /// The multi-camera particle filter's likelihood (`pose_likelihood.wgsl`).
    PoseLikelihood,
    /// The curve fit's foot points and error forms (`fit_foot_points.wgsl`).
    FitFootPoints,
}

impl ShaderModuleId {
    /// Every module, for validation.
    pub const ALL: &'static [ShaderModuleId] = &[
        ShaderModuleId::FieldBuild,
        ShaderModuleId::FieldBuildSplit,
        ShaderModuleId::LinearizeSubgroup,
        ShaderModuleId::LinearizeTree,
        ShaderModuleId::LinearizeSubgroupSplit,
        ShaderModuleId::LinearizeTreeSplit,
        ShaderModuleId::Reduce,
        ShaderModuleId::PoseLikelihood,
        ShaderModuleId::FitFootPoints,
    ];

    /// The module's name (used as its label and in error messages).
    pub fn name(self) -> &'static str {
        match self {
            ShaderModuleId::FieldBuild => "field_build",
            ShaderModuleId::FieldBuildSplit => "field_build (split input bindings)",
            ShaderModuleId::LinearizeSubgroup => "linearize (subgroup reduction)",
            ShaderModuleId::LinearizeTree => "linearize (tree reduction)",
            ShaderModuleId::LinearizeSubgroupSplit => {
                "linearize (subgroup reduction, split field bindings)"
            }
            ShaderModuleId::LinearizeTreeSplit => {
                "linearize (tree reduction, split field bindings)"
            }
            ShaderModuleId::Reduce => "reduce",
            ShaderModuleId::PoseLikelihood => "pose_likelihood",
            ShaderModuleId::FitFootPoints => "fit_foot_points",
        }
    }

    /// The files it concatenates, in order.
    pub fn files(self) -> &'static [&'static str] {
        match self {
            ShaderModuleId::FieldBuild => {
                &["field.wgsl", "field_build_access.wgsl", "field_build.wgsl"]
            }
            ShaderModuleId::FieldBuildSplit => &[
                "field.wgsl",
                "field_build_access_split.wgsl",
                "field_build.wgsl",
            ],
            ShaderModuleId::LinearizeSubgroup => &[
                "field.wgsl",
                "field_access.wgsl",
                "metric.wgsl",
                "linearize.wgsl",
                "linearize_reduce_subgroup.wgsl",
            ],
            ShaderModuleId::LinearizeTree => &[
                "field.wgsl",
                "field_access.wgsl",
                "metric.wgsl",
                "linearize.wgsl",
                "linearize_reduce_tree.wgsl",
            ],
            ShaderModuleId::LinearizeSubgroupSplit => &[
                "field.wgsl",
                "field_access_split.wgsl",
                "metric.wgsl",
                "linearize.wgsl",
                "linearize_reduce_subgroup.wgsl",
            ],
            ShaderModuleId::LinearizeTreeSplit => &[
                "field.wgsl",
                "field_access_split.wgsl",
                "metric.wgsl",
                "linearize.wgsl",
                "linearize_reduce_tree.wgsl",
            ],
            ShaderModuleId::Reduce => &["reduce.wgsl"],
            ShaderModuleId::PoseLikelihood => &["pose_likelihood.wgsl"],
            ShaderModuleId::FitFootPoints => &["fit_foot_points.wgsl"],
        }
    }

    /// Whether it uses subgroup operations (needs [`wgpu::Features::SUBGROUP`]).
    pub fn needs_subgroups(self) -> bool {
        matches!(
            self,
            ShaderModuleId::LinearizeSubgroup | ShaderModuleId::LinearizeSubgroupSplit
        )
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

//! The chainable setters of the option structs.

/// Writes one setter per field of an option struct: `name(self, value) -> Self` for the fields
/// listed first, and `name(self, value: impl Into<Option<T>>) -> Self` for the `Option<T>` fields
/// listed after `optional`, so that `.cell(0.02)` and `.cell(None)` both read naturally.
///
/// Why setters: the option structs are `#[non_exhaustive]` (a new option is not a breaking
/// change), which rules out struct literals with `..Default::default()` outside the crate.
macro_rules! setters {
    ($t:ty { $($name:ident: $ty:ty),* $(,)? } optional { $($oname:ident: $oty:ty),* $(,)? }) => {
        impl $t {
            $(
                #[doc = concat!(
                    "Sets [`", stringify!($name), "`](field@Self::", stringify!($name),
                    "), for chaining."
                )]
                #[must_use]
                pub fn $name(mut self, $name: $ty) -> Self {
                    self.$name = $name;
                    self
                }
            )*
            $(
                #[doc = concat!(
                    "Sets [`", stringify!($oname), "`](field@Self::", stringify!($oname),
                    ") (a value, or `None`), for chaining."
                )]
                #[must_use]
                pub fn $oname(mut self, $oname: impl Into<Option<$oty>>) -> Self {
                    self.$oname = $oname.into();
                    self
                }
            )*
        }
    };
}

pub(crate) use setters;

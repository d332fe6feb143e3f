//! The physics and the data it acts on: dust (Henyey-Greenstein, validated), the
//! volume in memory, the scene and camera, catalogs of dust and nebulae, and synthetic
//! nebulae. Depends on nothing else in the crate.

pub mod catalog;
pub mod dust;
pub mod memory;
pub mod nebulae;
pub mod scene;
pub mod synth;
pub mod units;
pub mod volume;

/// `FromStr` and `Display` for an enum of keywords, from one table, so that parsing,
/// printing and the list of choices in the error cannot drift apart:
/// `keywords!(Precision { F32 => "f32", F64 => "f64" });`
#[macro_export]
macro_rules! keywords {
    ($ty:ident { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                match s {
                    $($name => Ok(Self::$variant),)+
                    _ => Err(format!(
                        "'{s}' is not one of {}",
                        [$($name),+].join(", ")
                    )),
                }
            }
        }
        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(match self {
                    $(Self::$variant => $name,)+
                })
            }
        }
    };
}

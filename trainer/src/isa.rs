//! Which compiled copy of the trainer's element-wise kernels runs: the target's baseline,
//! AVX2 or AVX-512. The build targets any x86-64 (or aarch64) and the CPU's best copy is
//! picked at run time, unless `FASTRLAP_KERNELS` names one; the tests run every copy the
//! CPU can execute, so that a machine with AVX-512 checks the AVX2 copies too.
//!
//! The copies differ only in the instructions the compiler may use: Rust fuses no
//! multiply-add and reorders no float sum unless told to, and the kernels fix the order of
//! their sums (sixteen lanes, then the lanes in order), so every copy computes the same
//! bits. The matrix products are the gemm crate's, which picks its own kernels. The AVX-512
//! copy alone also computes the encoder's convolutions in place (`engine::direct`): the
//! same sums as the others' im2col and gemm, in another order.

use std::sync::OnceLock;

use anyhow::{Result, bail};

/// One compiled copy of the element-wise kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// What the target guarantees: SSE2 on x86-64, NEON on aarch64.
    Baseline,
    /// x86-64 with AVX, AVX2 and FMA.
    Avx2,
    /// x86-64 with AVX-512 (F, VL, BW, DQ) beside AVX2.
    Avx512,
}

/// The environment variable that names a copy: `baseline`, `avx2` or `avx512`.
pub const ENV: &str = "FASTRLAP_KERNELS";

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2, Isa::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Whether this CPU executes the copy.
    pub fn runs_here(self) -> bool {
        match self {
            Isa::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                Isa::Avx2.runs_here()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512dq")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx2 | Isa::Avx512 => false,
        }
    }

    /// The fastest copy for this CPU. AVX-512 only from Ice Lake on (VBMI2 and VNNI mark
    /// it): a Skylake-SP lowers its clock for 512-bit instructions and runs AVX2 faster.
    pub fn best() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if Isa::Avx512.runs_here()
                && std::arch::is_x86_feature_detected!("avx512vbmi2")
                && std::arch::is_x86_feature_detected!("avx512vnni")
            {
                return Isa::Avx512;
            }
        }
        if Isa::Avx2.runs_here() {
            Isa::Avx2
        } else {
            Isa::Baseline
        }
    }
}

/// An [`Isa`] this CPU was found to execute: what the kernels take, so that none runs an
/// instruction the CPU lacks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Kernels(Isa);

impl Kernels {
    /// `isa`, where this CPU executes it.
    pub fn of(isa: Isa) -> Option<Kernels> {
        isa.runs_here().then_some(Kernels(isa))
    }

    /// Every copy this CPU executes.
    pub fn here() -> Vec<Kernels> {
        Isa::ALL.into_iter().filter_map(Kernels::of).collect()
    }

    /// The fastest copy for this CPU.
    pub fn best() -> Kernels {
        Kernels(Isa::best())
    }

    pub fn isa(self) -> Isa {
        self.0
    }

    /// The copy `FASTRLAP_KERNELS` names, or [`Kernels::best`] where it is unset; refuses a
    /// name it does not know and a copy this CPU cannot execute.
    pub fn from_env() -> Result<Kernels> {
        let Some(value) = std::env::var_os(ENV) else {
            return Ok(Kernels::best());
        };
        let value = value.to_string_lossy();
        let Some(isa) = Isa::ALL.into_iter().find(|i| i.name() == value.trim()) else {
            bail!("{ENV}={value}: not one of baseline, avx2, avx512");
        };
        Kernels::of(isa).ok_or_else(|| {
            anyhow::anyhow!(
                "{ENV}={value}: this CPU cannot execute that copy (it runs {})",
                names(&Kernels::here())
            )
        })
    }

    /// The copy agents use unless told otherwise: [`Kernels::from_env`], read once. A bad
    /// value falls back to [`Kernels::best`] here; the trainer's `main` refuses it first.
    pub fn chosen() -> Kernels {
        static CHOSEN: OnceLock<Kernels> = OnceLock::new();
        *CHOSEN.get_or_init(|| Kernels::from_env().unwrap_or_else(|_| Kernels::best()))
    }
}

fn names(kernels: &[Kernels]) -> String {
    let names: Vec<_> = kernels.iter().map(|k| k.isa().name()).collect();
    names.join(", ")
}

/// Defines `fn NAME(kernels: Kernels, args...)` that runs `body` compiled for that copy: the body once
/// inlined into a function for each instruction set, and a match that calls the one asked
/// for. The body returns nothing and takes no generic parameters.
macro_rules! dispatched {
    ($(#[$attr:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$attr])*
        #[allow(unsafe_code)] // calling a copy compiled for features the target lacks
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(kernels: $crate::isa::Kernels, $($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            fn avx2($($arg: $ty),*) {
                body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx,avx2,fma,avx512f,avx512vl,avx512bw,avx512dq")]
            #[allow(clippy::too_many_arguments)]
            fn avx512($($arg: $ty),*) {
                body($($arg),*)
            }
            match kernels.isa() {
                $crate::isa::Isa::Baseline => body($($arg),*),
                // SAFETY: a `Kernels` holds only an Isa whose `runs_here` holds, so the CPU
                // has every feature these copies were compiled for.
                #[cfg(target_arch = "x86_64")]
                $crate::isa::Isa::Avx2 => unsafe { avx2($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                $crate::isa::Isa::Avx512 => unsafe { avx512($($arg),*) },
                #[cfg(not(target_arch = "x86_64"))]
                $crate::isa::Isa::Avx2 | $crate::isa::Isa::Avx512 => body($($arg),*),
            }
        }
    };
}
pub(crate) use dispatched;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_baseline_runs_everywhere_and_the_best_runs_here() {
        let here = Kernels::here();
        assert!(here.contains(&Kernels::of(Isa::Baseline).unwrap()));
        assert!(here.contains(&Kernels::best()));
        assert!(here.contains(&Kernels::chosen()));
    }

    #[test]
    fn names_round_trip() {
        for isa in Isa::ALL {
            assert_eq!(Isa::ALL.iter().find(|i| i.name() == isa.name()), Some(&isa));
        }
    }
}

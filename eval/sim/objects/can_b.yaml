name: can_b
known: false
description: drink can, printed aluminium (smooth)
outline: {kind: rect, size_mm: [62, 80]}
visual: {kind: print, base: 120, contrast: 0.8, density: 1.6}
tactile: {kind: flat, roughness_mm: 0.004}

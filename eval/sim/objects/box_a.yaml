name: box_a
known: true
description: printed cardboard box (smooth, flat face)
outline: {kind: rect, size_mm: [70, 56]}
visual: {kind: print, base: 150, contrast: 0.8, density: 1.5}
tactile: {kind: flat, roughness_mm: 0.003}

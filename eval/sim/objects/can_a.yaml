name: can_a
known: true
description: food can with a paper label (smooth)
outline: {kind: rect, size_mm: [66, 76]}
visual: {kind: label, base: 170, contrast: 0.85, density: 1.8, label_fraction: 0.85}
tactile: {kind: flat, roughness_mm: 0.004}

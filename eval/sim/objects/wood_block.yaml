name: wood_block
known: true
small: true
description: small wooden block; grain felt as shallow ridges
outline: {kind: rect, size_mm: [44, 40]}
visual: {kind: grain, base: 160, contrast: 0.4, density: 1.0}
tactile: {kind: ridges, amplitude_mm: 0.05, period_mm: 1.0, angle_deg: 0, roughness_mm: 0.04}

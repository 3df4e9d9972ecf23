name: scale
known: true
description: large kitchen scale; plain housing, a few buttons and seams
outline: {kind: rect, size_mm: [180, 170]}
visual: {kind: plain, base: 60, contrast: 0.2}
tactile: {kind: bumps, amplitude_mm: 0.0, period_mm: 3.0, roughness_mm: 0.05}

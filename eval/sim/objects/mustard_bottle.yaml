name: mustard_bottle
known: true
description: large mustard bottle; mostly plain yellow plastic, moulded seams
outline: {kind: rect, size_mm: [96, 190]}
visual: {kind: plain, base: 185, contrast: 0.15}
tactile: {kind: bumps, amplitude_mm: 0.03, period_mm: 4.0, roughness_mm: 0.03}

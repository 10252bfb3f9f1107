"""Grounded physical Q&A and composition captions over PhysVGGT predictions
(`physlabel ask`, `physlabel describe`; docs/ask.md).

From one image: the predictor's dense maps and mass (physlabel.predict), regions from the
segment stage's segmenters (classical or SAM2), and per region the median and spread of
every property, the nearest material, area share and grip force (table.py). A
vision-language model gets the image, the numbered regions and that table, and answers
(conversation.py) or captions (caption.py); every physical number in its text is checked
against the table (grounding.py), an answer with numbers not in the table is asked again
once, and what stays ungrounded is marked.
"""

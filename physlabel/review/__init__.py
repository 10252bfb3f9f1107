"""Look at and fix the labels: human corrections (`corrections`), the review pages
(`pages`), their local server (`server`) and static export (`export`). docs/review.md."""

"""bucketfill.service"""
